"""The safety layer: DWA's admissibility check on another controller's wheel commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shield_reference import ReferenceShield, load_pairs

from pew_runtime.contract.dwa import DWAConfig, DWAController, ShieldedModel
from pew_runtime.contract.spec import Spec

SPEC = Spec()
NB = SPEC.lidar.policy_beams
TOP = SPEC.robot.max_wheel_speed
MODELS = Path(__file__).resolve().parents[1] / "models"


def _obs(beams: np.ndarray, wheels=(0.0, 0.0), dist: float = 4.0, bearing: float = 0.0):
    return np.concatenate([beams, [dist, bearing], wheels]).astype(np.float32)


def _wall_ahead(metres: float) -> np.ndarray:
    beams = np.ones(NB, np.float32)
    centres = SPEC.lidar.angle_min + (np.arange(NB) + 0.5) * 2 * np.pi / NB
    beams[np.abs(centres) < 1.0] = metres / SPEC.lidar.range_max
    return beams


def test_a_free_command_passes_unchanged() -> None:
    ctrl = DWAController(SPEC)
    for proposal in ([TOP, TOP], [0.3 * TOP, 0.5 * TOP], [-0.2 * TOP, 0.2 * TOP]):
        out = ctrl.shield(_obs(np.ones(NB, np.float32), (TOP, TOP)), np.array(proposal))
        np.testing.assert_array_equal(out, proposal)


def test_a_command_into_a_wall_is_slowed_and_the_rows_are_independent() -> None:
    ctrl = DWAController(SPEC)
    full = np.array([TOP, TOP])
    obs = np.stack([_obs(_wall_ahead(0.25), (TOP, TOP)), _obs(np.ones(NB), (TOP, TOP))])
    out = ctrl.shield(obs, np.stack([full, full]))
    assert out.shape == (2, 2)
    # at full speed 0.25 m from a wall: the command is replaced by a slower one that DWA admits
    assert out[0].mean() < 0.7 * TOP
    assert ctrl._arcs(obs[:1, :NB].astype(np.float64), out[:1, :1], out[:1, 1:]).ok.all()
    np.testing.assert_array_equal(out[1], full)  # the open row keeps its command


def test_the_one_command_check_agrees_with_the_window_rule_it_shortcuts() -> None:
    """shield() judges the proposal alone first (DWAController._admissible); it must admit
    exactly what the full rule (_arcs) admits, close calls at the margin included."""
    ctrl = DWAController(SPEC)
    rng = np.random.default_rng(7)
    n = 3000
    beams = np.ones((n, NB))
    close = rng.integers(0, NB, (n, 5))
    for j in range(5):  # a few returns, some right at the margin of the robot's path
        beams[np.arange(n), close[:, j]] = rng.uniform(0.02, 0.5, n)
    beams[rng.random((n, NB)) < 0.02] = np.inf  # no return at all in a sector
    wl, wr = rng.uniform(-TOP, TOP, (2, n))
    wr[:200] = wl[:200]  # straight lines: the small-turn branch
    fast = ctrl._admissible(beams, wl, wr)
    full = ctrl._arcs(beams, wl[:, None], wr[:, None]).ok[:, 0]
    one = np.array([ctrl.admits(b, lw, rw) for b, lw, rw in zip(beams, wl, wr, strict=True)])
    np.testing.assert_array_equal(fast, full)
    np.testing.assert_array_equal(one, full)
    assert 0.2 < fast.mean() < 0.9  # both outcomes well represented


@pytest.fixture(scope="module")
def recorded() -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The recorded (observation, command) pairs and the reference's decisions on them."""
    obs, commands, learned = load_pairs()
    return obs, commands, {**ReferenceShield(SPEC).decide(obs, commands), "learned": learned}


def test_the_recorded_pairs_cover_every_decision(recorded) -> None:
    obs, _, ref = recorded
    n_scans = len(np.unique(obs, axis=0))
    assert len(obs) >= 2000 and n_scans >= 200
    assert 0.2 < ref["kept"][ref["learned"]].mean() < 0.9  # the shipped LL's own commands
    assert ref["kept"].sum() >= 500 and (ref["choice"] >= 0).sum() >= 300
    assert ref["stuck"].sum() >= 50  # boxed in: the turn in place


def test_the_one_command_check_decides_as_the_reference_on_recorded_pairs(recorded) -> None:
    obs, commands, ref = recorded
    ctrl = DWAController(SPEC)
    one = np.array([ctrl.admits(o[:NB], *c) for o, c in zip(obs, commands, strict=True)])
    np.testing.assert_array_equal(one, ref["kept"])
    batched = ctrl._admissible(obs[:, :NB].astype(np.float64), *commands.T.astype(np.float64))
    np.testing.assert_array_equal(batched, ref["kept"])


class _Replay:
    """A stand-in LL model that proposes the recorded command given to it."""

    path = Path("replay.onnx")

    def __init__(self) -> None:
        self.command = np.zeros((1, 2), np.float32)

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        return {"wheel_speeds": self.command.copy()}


def _decisions_hold(
    out: np.ndarray, obs: np.ndarray, ref: dict[str, np.ndarray], cfg: DWAConfig | None = None
) -> None:
    """``out`` is what the reference gives, within float32 rounding, with the same window
    candidate chosen wherever a refused command was replaced by one."""
    np.testing.assert_allclose(out, ref["wheels"], rtol=0, atol=1e-4)
    _, wl, wr = ReferenceShield(SPEC, cfg).window(np.asarray(obs, np.float64))
    gap = (wl - out[:, :1]) ** 2 + (wr - out[:, 1:]) ** 2
    replaced = ref["choice"] >= 0
    np.testing.assert_array_equal(gap[replaced].argmin(axis=1), ref["choice"][replaced])


def test_the_shield_replaces_as_the_reference_on_recorded_pairs(recorded) -> None:
    """The batched shield (the evaluation's) gives the reference's command: the proposal
    where admissible, the same nearest candidate where not, the turn in place where boxed
    in."""
    obs, commands, ref = recorded
    _decisions_hold(DWAController(SPEC).shield(obs, commands), obs, ref)


@pytest.mark.parametrize(
    "params",
    [{}, {"margin": 0.6, "clearance_cap": 0.1}, {"wheel_accel": 2.0, "clearance_cap": 0.1}],
    ids=["defaults", "margin-beyond-clearance-cap", "braking-beyond-clearance-cap"],
)
def test_the_runtime_wrapper_decides_as_the_reference_one_pair_at_a_time(params) -> None:
    """ShieldedModel at batch 1, as the runtime calls it, on every recorded pair. With a
    margin or a braking distance beyond the clearance cap, points beyond the cap decide too:
    the window's rule must not drop them."""
    cfg = DWAConfig(**params)
    obs, commands, _ = load_pairs()
    ref = ReferenceShield(SPEC, cfg).decide(obs, commands)
    assert ref["kept"].any() and (ref["choice"] >= 0).any()
    replay = _Replay()
    model = ShieldedModel(replay, SPEC, cfg)
    out = np.empty_like(commands)
    for i, (o, c) in enumerate(zip(obs, commands, strict=True)):
        replay.command[0] = c
        got = model.run(obs=o[None])["wheel_speeds"]
        assert got.dtype == np.float32 and got.shape == (1, 2)
        out[i] = got[0]
    _decisions_hold(out, obs, ref, cfg)


def test_boxed_in_turns_toward_the_open_side() -> None:
    ctrl = DWAController(SPEC)
    beams = np.full(NB, 0.12 / SPEC.lidar.range_max, np.float32)  # walls 12 cm all round
    beams[NB // 2 :] = 0.13 / SPEC.lidar.range_max  # a little more room on the left
    left, right = ctrl.shield(_obs(beams), np.array([TOP, TOP]))
    assert right > 0 > left  # in place, toward the left


class _FixedLL:
    """A stand-in LL model: always full speed ahead."""

    path = Path("fixed.onnx")

    def run(self, **inputs: np.ndarray) -> dict[str, np.ndarray]:
        return {"wheel_speeds": np.full((1, 2), TOP, np.float32)}


def test_the_runtime_wrapper_filters_the_models_output_and_keeps_its_attributes() -> None:
    model = ShieldedModel(_FixedLL(), SPEC)
    assert model.path.name == "fixed.onnx"
    near = model.run(obs=_obs(_wall_ahead(0.25), (TOP, TOP))[None])["wheel_speeds"]
    free = model.run(obs=_obs(np.ones(NB), (TOP, TOP))[None])["wheel_speeds"]
    assert near.dtype == np.float32 and near.shape == (1, 2)
    assert near.mean() < 0.7 * TOP
    np.testing.assert_array_equal(free, np.full((1, 2), TOP, np.float32))


def test_navigation_shield_is_a_config_setting() -> None:
    from pew_runtime.node.config import RuntimeConfig

    assert RuntimeConfig().navigation.shield is True  # on the robot it is on unless refused
    cfg = RuntimeConfig.from_dict({"navigation": {"shield": False}})
    assert cfg.navigation.shield is False
    assert "shield = false" in cfg.to_toml()


def test_evaluation_through_the_runtime_writes_the_shield_out_either_way() -> None:
    """The runtime's default is on, so the harness must say off for the paper's tables."""
    import tomllib

    from pew_runtime.node.config import RuntimeConfig
    from training.evaluation.evaluate import EvalConfig
    from training.evaluation.through_runtime import RuntimeEvalOptions, runtime_config_text

    opts = RuntimeEvalOptions()
    for shield in (False, True):
        cfg = EvalConfig(
            methods=("pew-hrl",), worlds=("val-00",), shield=shield, dwa={"margin": 0.03}
        )
        runtime = RuntimeConfig.from_dict(tomllib.loads(runtime_config_text("pew-hrl", cfg, opts)))
        assert runtime.navigation.shield is shield
        assert runtime.dwa.margin == (0.03 if shield else RuntimeConfig().dwa.margin)
    dwa = runtime_config_text("dwa", EvalConfig(methods=("dwa",), worlds=("val-00",)), opts)
    assert RuntimeConfig.from_dict(tomllib.loads(dwa)).navigation.controller == "dwa"
    # A METHOD+shield row runs METHOD with the shield whatever --shield says.
    plain = EvalConfig(methods=("pew-hrl+shield",), worlds=("val-00",), dwa={"margin": 0.03})
    row = tomllib.loads(runtime_config_text("pew-hrl+shield", plain, opts))
    assert RuntimeConfig.from_dict(row).navigation.shield is True
    assert RuntimeConfig.from_dict(row).dwa.margin == 0.03


@pytest.mark.skipif(not (MODELS / "hl_lidar.pt").exists(), reason="needs the shipped models")
def test_the_shield_ends_the_shipped_hls_collisions_on_scanned_maps(tmp_path: Path) -> None:
    """The measured effect, small: the shipped Lidar + Target on scanned homes collides in
    about a quarter of its episodes; with the shield, (almost) never."""
    from training.eval_cli import main as eval_main

    collisions = {}
    for shield in (False, True):
        out = tmp_path / f"{shield}.json"
        argv = [
            "--methods", "hl-lidar", "--worlds", "val-scan", "--bins", "5-8",
            "--episodes", "24", "--seed", "0", "--json", str(out),
        ] + (["--shield"] if shield else [])  # fmt: skip
        assert eval_main(argv) == 0
        report = json.loads(out.read_text())
        assert report["config"].get("shield", False) is shield
        eps = [e for r in report["results"] for e in r["episodes"]]
        collisions[shield] = sum(e["outcome"] == "collision" for e in eps)
    assert collisions[False] >= 3, collisions
    assert collisions[True] <= 1, collisions


def test_shield_is_refused_with_ray(capsys: pytest.CaptureFixture[str]) -> None:
    from training.eval_cli import main as eval_main

    assert eval_main(["--methods", "hl-lidar", "--shield", "--ray"]) == 2
    assert "--shield does not run with --ray" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.skipif(not (MODELS / "hl_lidar.onnx").exists(), reason="needs the shipped models")
def test_the_shield_runs_through_the_deployed_stack(tmp_path: Path) -> None:
    """navigation.shield through the bridge and the runtime: the same episodes end the same
    way as in-process with --shield, and none in a collision (12 of val-scan's 5-8 m
    episodes collided 4 times without it when this was written)."""
    from training.eval_cli import main as eval_main

    out = tmp_path / "r.json"
    argv = [
        "--methods", "hl-lidar", "--worlds", "val-scan", "--bins", "5-8", "--episodes", "12",
        "--seed", "0", "--shield", "--through-runtime", "--compare", "--json", str(out),
    ]  # fmt: skip
    assert eval_main(argv) == 0
    report = json.loads(out.read_text())
    eps = [e for r in report["results"] for e in r["episodes"]]
    assert len(eps) == 12 and not any(e["outcome"] == "collision" for e in eps)
    assert report["agreement"]["hl-lidar"]["agreement"] >= 10 / 12


@pytest.mark.slow
@pytest.mark.skipif(not (MODELS / "pew_hrl.onnx").exists(), reason="needs the shipped models")
def test_the_default_stack_on_pybullet_physics_does_not_collide_on_scanned_maps(
    tmp_path: Path,
) -> None:
    """The runtime's default (shield on) on the robot stand-in, on scanned homes (built as
    meshes by the bridge): without the shield 40 % of such episodes collided when this was
    written (docs/results.md, "The safety layer"); with it none of 90 did."""
    from training.eval_cli import main as eval_main

    out = tmp_path / "r.json"
    argv = [
        "--methods", "pew-hrl", "--worlds", "val-scan", "--bins", "5-8", "--episodes", "6",
        "--seed", "0", "--shield", "--through-runtime", "--physics", "pybullet",
        "--decisions", "schedule", "--json", str(out),
    ]  # fmt: skip
    assert eval_main(argv) == 0
    eps = [e for r in json.loads(out.read_text())["results"] for e in r["episodes"]]
    assert len(eps) == 6 and not any(e["outcome"] == "collision" for e in eps)
    assert sum(e["outcome"] == "arrived" for e in eps) >= 4
