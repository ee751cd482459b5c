"""How far the bridge's pybullet robot is from the training env's.

    python benchmarks/sim_gap.py [--world val-00] [--poses 300] [--seed 0] [--json F] [--png F]

The training env (and ``pew-nav sim --physics kinematic``) moves the robot along the exact arc
of its wheel speeds, casts the lidar on a 0.05 m occupancy grid and checks collision as the
body disc against occupied cells. ``pew-nav sim --physics pybullet`` runs rigid-body physics on
the URDF. This prints, for the same commands and poses in one world:

* **dynamics**: body speed over time after a step command (straight, turn on the spot, arc),
  the time to 63 % / 95 % of the commanded speed, the steady-state ratio, and the pose gap
  after 1 s; the stop from full speed (distance coasted);
* **drift**: pose gap after 3 s of random wheel commands, each held for 0.5 s;
* **lidar**: per-beam range differences at random free poses (both sims at the same pose);
* **contact**: at poses 0-6 cm from an obstacle (by the grid), how often the grid's disc test,
  pybullet's contact test (what the bridge counts as a collision) and the runtime's lidar
  check (a return nearer than the body radius) agree.

Use a ``val`` world (the default) or a ``train`` seed: what this measures is the robot, and it
is measured to set the training env's tolerances, which is a selection decision.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pew_runtime.contract.controllers import wheels_to_body
from pew_runtime.contract.spec import DEFAULT_SPEC
from sim_bridge.bridge.kinematic_sim import KinematicSim
from sim_bridge.bridge.pybullet_sim import PybulletSim
from sim_bridge.grid.actuation import Actuation, ActuationConfig
from sim_bridge.worlds.catalog import load_world

SPEC = DEFAULT_SPEC
DT = SPEC.control.ll_period_s
W_MAX = SPEC.robot.max_wheel_speed
STEPS = {  # wheel speeds (left, right) in rad/s from rest
    "straight": (W_MAX, W_MAX),
    "turn": (-W_MAX, W_MAX),
    "arc": (0.5 * W_MAX, W_MAX),
}


def body_twist(wheels: tuple[float, float]) -> tuple[float, float]:
    v, w = wheels_to_body(np.array(wheels), SPEC)
    return float(v), float(w)


def _rise_time(series: np.ndarray, target: float, fraction: float, dt: float) -> float:
    if abs(target) < 1e-9:
        return math.nan
    reached = np.nonzero(series / target >= fraction)[0]
    return float(reached[0] * dt) if len(reached) else math.inf


def step_response(sim: PybulletSim, pose: np.ndarray, wheels: tuple[float, float]) -> dict:
    """Body speed after a step command, sampled every physics step for 1 s (pybullet)."""
    sim.reset(tuple(pose))
    sim.step(0.5)  # settle on the wheels
    sim.reset(tuple(pose))
    sim.set_wheel_speeds(*wheels)
    v_cmd, w_cmd = body_twist(wheels)
    vs, ws = [], []
    for _ in range(round(1.0 / sim.time_step)):
        sim.step(sim.time_step)
        odo = sim.odometry()
        vs.append(odo.vx)
        ws.append(odo.wz)
    v, w = np.array(vs), np.array(ws)
    main, target = (w, w_cmd) if abs(v_cmd) < 1e-9 else (v, v_cmd)
    t10, t90 = (_rise_time(main, target, f, sim.time_step) for f in (0.1, 0.9))
    return {
        "command": list(wheels),
        # the ramp's slope between 10 % and 90 %: the acceleration limit it behaves as
        "accel": float(0.8 * abs(target) / (t90 - t10)) if t90 > t10 else math.inf,
        "t63_s": _rise_time(main, target, 0.63, sim.time_step),
        "t95_s": _rise_time(main, target, 0.95, sim.time_step),
        "steady_v_ratio": float(np.mean(v[-30:]) / v_cmd) if abs(v_cmd) > 1e-9 else math.nan,
        "steady_w_ratio": float(np.mean(w[-30:]) / w_cmd) if abs(w_cmd) > 1e-9 else math.nan,
        "v": v.tolist(),
        "w": w.tolist(),
    }


def pose_gap(a: tuple[float, float, float], b: tuple[float, float, float]) -> tuple[float, float]:
    return math.hypot(a[0] - b[0], a[1] - b[1]), abs(math.remainder(a[2] - b[2], 2 * math.pi))


def drive_both(
    pb_sim: PybulletSim, kin: KinematicSim, pose: np.ndarray, commands: np.ndarray
) -> tuple[float, float]:
    """Pose gap after running the same 10 Hz wheel commands in both sims from ``pose``."""
    pb_sim.reset(tuple(pose))
    kin.reset(tuple(pose))
    for wl, wr in commands:
        for sim in (pb_sim, kin):
            sim.set_wheel_speeds(float(wl), float(wr))
            sim.step(DT)
    return pose_gap(pb_sim.pose(), kin.pose())


def actuated_step(backend, act_cfg: ActuationConfig, wheels: tuple[float, float]) -> dict:
    """The grid env's robot under ``act_cfg``: t63/t95 of the same step, at 10 Hz."""
    act = Actuation(act_cfg, 1, SPEC, np.random.default_rng(0))
    pose = np.zeros((1, 3))
    v_cmd, w_cmd = body_twist(wheels)
    series = []
    for _ in range(10):
        pose = act.move(backend, pose, np.array([wheels]), np.array([0]), DT)
        series.append(act.velocity[0].copy())
    main, target = (np.array(series)[:, 1], w_cmd) if abs(v_cmd) < 1e-9 else (
        np.array(series)[:, 0], v_cmd)  # fmt: skip
    # the period's end is when the value was reached at the latest: a step of DT resolution
    return {
        "t63_s": _rise_time(main, target, 0.63, DT) + DT,
        "t95_s": _rise_time(main, target, 0.95, DT) + DT,
    }


def drive_actuated(
    backend, act: Actuation, pose: np.ndarray, commands: np.ndarray
) -> tuple[float, float, float]:
    act.reset(np.array([0]))
    p = pose[None].astype(np.float64)
    for wl, wr in commands:
        p = act.move(backend, p, np.array([[wl, wr]]), np.array([0]), DT)
    return float(p[0, 0]), float(p[0, 1]), float(p[0, 2])


def stop_distance(sim: PybulletSim, pose: np.ndarray) -> float:
    """Metres coasted after a zero command from full forward speed (pybullet; kinematic: 0)."""
    sim.reset(tuple(pose))
    sim.set_wheel_speeds(W_MAX, W_MAX)
    sim.step(1.0)
    before = sim.pose()
    sim.set_wheel_speeds(0.0, 0.0)
    sim.step(1.0)
    return pose_gap(before, sim.pose())[0]


def near_obstacle_poses(kin: KinematicSim, rng: np.random.Generator, n: int) -> np.ndarray:
    """Poses whose disc is 0-6 cm from an occupied cell by the grid (free at margin 0)."""
    backend = kin.backend
    width, height = kin.world.size_m
    found: list[np.ndarray] = []
    for _ in range(2000):
        cand = np.column_stack(
            [rng.uniform(0, width, 4000), rng.uniform(0, height, 4000), rng.uniform(-3, 3, 4000)]
        )
        ok = ~backend.collides(cand[:, :2]) & backend.collides(cand[:, :2], margin=0.06)
        found.append(cand[ok])
        if sum(len(f) for f in found) >= n:
            break
    return np.concatenate(found)[:n]


def measure(world_name: str, n_poses: int, seed: int) -> dict[str, Any]:
    world = load_world(world_name)
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"world": world_name, "poses": n_poses, "seed": seed}
    with PybulletSim(world, SPEC) as pb_sim, KinematicSim(world, SPEC) as kin:
        backend = kin.backend
        width, height = world.size_m

        def free_poses(n: int, clearance: float) -> np.ndarray:
            found: list[np.ndarray] = []
            for _ in range(200):
                cand = np.column_stack(
                    [
                        rng.uniform(0, width, 50 * n),
                        rng.uniform(0, height, 50 * n),
                        rng.uniform(-math.pi, math.pi, 50 * n),
                    ]
                )
                found.append(cand[~backend.collides(cand[:, :2], margin=clearance)])
                if sum(len(f) for f in found) >= n:
                    return np.concatenate(found)[:n]
            raise ValueError(f"{world_name}: no {n} poses with {clearance} m clearance")

        open_pose = free_poses(1, 0.6)[0]  # room to drive 1 s (0.5 m) straight or in an arc
        out["dynamics"] = {k: step_response(pb_sim, open_pose, w) for k, w in STEPS.items()}
        out["stop_distance_m"] = stop_distance(pb_sim, open_pose)
        # The training env's model at the accelerations measured here (no randomisation).
        a_lin, a_ang = out["dynamics"]["straight"]["accel"], out["dynamics"]["turn"]["accel"]
        fitted = ActuationConfig(accel_lin=(a_lin, a_lin), accel_ang=(a_ang, a_ang))
        out["fitted"] = {"accel_lin": a_lin, "accel_ang": a_ang}
        for k, w in STEPS.items():
            out["dynamics"][k]["model"] = actuated_step(backend, fitted, w)
        act = Actuation(fitted, 1, SPEC, np.random.default_rng(0))

        gaps, model_gaps = [], []
        for pose in free_poses(40, 0.6):
            # a random wheel command held for 0.5 s, six in a row (an LL changes its mind
            # less often than every period; every-period flips mostly measure wheel slip)
            commands = np.repeat(rng.uniform(-W_MAX, W_MAX, (6, 2)), 5, axis=0)
            gaps.append(drive_both(pb_sim, kin, pose, commands))
            model_gaps.append(pose_gap(pb_sim.pose(), drive_actuated(backend, act, pose, commands)))
        g, m = np.array(gaps), np.array(model_gaps)
        out["drift_3s"] = {
            "position_m": _quantiles(g[:, 0]),
            "yaw_rad": _quantiles(g[:, 1]),
            "model_position_m": _quantiles(m[:, 0]),
            "model_yaw_rad": _quantiles(m[:, 1]),
        }

        diffs, min_gaps = [], []
        for pose in free_poses(n_poses, 0.05):
            pb_sim.reset(tuple(pose))
            kin.reset(tuple(pose))
            a, b = pb_sim.scan().astype(np.float64), kin.scan().astype(np.float64)
            both = np.isfinite(a) & np.isfinite(b)
            diffs.append(np.abs(a[both] - b[both]))
            min_gaps.append(float(np.min(a) - np.min(b)))
        d = np.concatenate(diffs)
        out["lidar"] = {
            "abs_diff_m": _quantiles(d),
            "beams_over_5cm": float(np.mean(d > 0.05)),
            "min_range_pybullet_minus_grid_m": _quantiles(np.array(min_gaps), signed=True),
        }

        radius = SPEC.robot.body_radius
        table = {"grid_free_pybullet_contact": 0, "pybullet_contact_lidar_sees_it": 0, "n": 0}
        by_margin: dict[str, list[int]] = {}
        for pose in near_obstacle_poses(kin, rng, n_poses):
            pb_sim.reset(tuple(pose))
            contact = pb_sim.in_collision()
            lidar_contact = bool(np.min(pb_sim.scan()) < radius)
            gap_cm = next(
                c for c in range(1, 7) if backend.collides(pose[None, :2], margin=c / 100)[0]
            )
            by_margin.setdefault(f"{gap_cm - 1}-{gap_cm} cm", [0, 0])
            by_margin[f"{gap_cm - 1}-{gap_cm} cm"][0] += int(contact)
            by_margin[f"{gap_cm - 1}-{gap_cm} cm"][1] += 1
            table["n"] += 1
            table["grid_free_pybullet_contact"] += int(contact)
            table["pybullet_contact_lidar_sees_it"] += int(contact and lidar_contact)
        out["contact"] = {
            **table,
            "pybullet_contacts_by_grid_clearance": dict(sorted(by_margin.items())),
        }
    return out


def _quantiles(x: np.ndarray, signed: bool = False) -> dict[str, float]:
    x = np.asarray(x, dtype=np.float64)
    qs = (5, 50, 95) if signed else (50, 90, 99)
    return {f"p{q}": float(np.percentile(x, q)) for q in qs} | {"max": float(np.max(x))}


def report_lines(r: dict[str, Any]) -> list[str]:
    lines = [f"world {r['world']}, {r['poses']} poses, seed {r['seed']}", "", "dynamics:"]
    for name, s in r["dynamics"].items():
        mo = s["model"]
        lines.append(
            f"  {name:8s} pybullet t63 {s['t63_s'] * 1000:4.0f} ms t95 {s['t95_s'] * 1000:4.0f} ms"
            f" (ramp {s['accel']:.2f}/s^2), steady v {s['steady_v_ratio']:.3f}x "
            f"w {s['steady_w_ratio']:.3f}x | model t63 {mo['t63_s'] * 1000:4.0f} ms "
            f"t95 {mo['t95_s'] * 1000:4.0f} ms | ideal 100 ms"
        )
    lines.append(f"  stop from full speed: pybullet coasts {r['stop_distance_m'] * 100:.1f} cm")
    f = r["fitted"]
    lines.append(
        f"  model fitted here: accel_lin {f['accel_lin']:.2f} m/s^2, accel_ang "
        f"{f['accel_ang']:.2f} rad/s^2"
    )
    d = r["drift_3s"]
    for label, pos, yaw in (
        ("ideal", "position_m", "yaw_rad"),
        ("model", "model_position_m", "model_yaw_rad"),
    ):
        lines.append(
            f"drift from pybullet after 3 s of random commands, {label}: position p50 "
            f"{d[pos]['p50']:.3f} m, p90 {d[pos]['p90']:.3f} m; yaw p50 {d[yaw]['p50']:.3f} rad, "
            f"p90 {d[yaw]['p90']:.3f} rad"
        )
    li = r["lidar"]
    lines.append(
        f"lidar |pybullet - grid|: p50 {li['abs_diff_m']['p50'] * 100:.1f} cm, "
        f"p99 {li['abs_diff_m']['p99'] * 100:.1f} cm, beams > 5 cm {li['beams_over_5cm']:.3f}; "
        f"nearest return pybullet - grid p5/p50/p95 "
        + "/".join(
            f"{li['min_range_pybullet_minus_grid_m'][k] * 100:+.1f}" for k in ("p5", "p50", "p95")
        )
        + " cm"
    )
    c = r["contact"]
    lines.append(
        f"contact at grid clearance 0-6 cm: pybullet counts a collision in "
        f"{c['grid_free_pybullet_contact']}/{c['n']}; the lidar check sees "
        f"{c['pybullet_contact_lidar_sees_it']} of those"
    )
    for k, (hits, n) in c["pybullet_contacts_by_grid_clearance"].items():
        lines.append(f"  grid clearance {k}: pybullet contact in {hits}/{n}")
    return lines


def plot(r: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(r["dynamics"]), figsize=(12, 3.2))
    for ax, (name, s) in zip(axes, r["dynamics"].items(), strict=True):
        v_cmd, w_cmd = body_twist(tuple(s["command"]))
        t = np.arange(1, len(s["v"]) + 1) / 120.0
        ax.plot(t, s["v"], label="v pybullet (m/s)")
        ax.plot(t, s["w"], label="w pybullet (rad/s)")
        ax.axhline(v_cmd, ls="--", c="C0", lw=0.8, label="v kinematic")
        ax.axhline(w_cmd, ls="--", c="C1", lw=0.8, label="w kinematic")
        ax.set_title(name)
        ax.set_xlabel("s after the step")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"step responses, pybullet vs the training env ({r['world']})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--world", default="val-00", help="a val world or a train seed (default val-00)")
    p.add_argument("--poses", type=int, default=300, help="poses for the lidar and contact checks")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, help="write the figures as JSON here")
    p.add_argument("--png", type=Path, help="plot the step responses here")
    args = p.parse_args(argv)
    if args.poses < 10:
        p.error(f"--poses must be >= 10, got {args.poses}")
    try:
        r = measure(args.world, args.poses, args.seed)
    except (ValueError, FileNotFoundError) as exc:
        print(f"sim_gap: {exc}", file=sys.stderr)
        return 2
    print("\n".join(report_lines(r)))
    if args.json:
        args.json.write_text(json.dumps(r, indent=1))
    if args.png:
        plot(r, args.png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
