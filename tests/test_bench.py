"""``pew-nav bench``: one --quick run on freshly initialised tiny models (JSON keys and sane
figures), FLOP counting against the analytic count, torch-less operation, and bad input.

The e2e phase starts ``pew-nav run`` and an echo process on a free loopback port (never 7447);
every session obeys the network rule (``benchmarks.bench_e2e`` checks each config it opens).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from benchmarks import bench_cli, bench_models
from benchmarks.machine import cpu_percent, proc_sample
from pew_runtime.contract.spec import DEFAULT_SPEC

pytestmark = pytest.mark.timeout(120)

REPO = Path(__file__).resolve().parent.parent
SPEC = DEFAULT_SPEC
LL_HIDDEN = 32


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Tiny pew, hl and ll networks, exported as 'pew-nav export' does (checkpoints kept, so
    the bench can time torch eager beside onnxruntime)."""
    from export.manifest import write_manifest
    from export.pipeline import ExportOptions, export_network
    from training.nets.checkpoint import load_checkpoint, save_fresh_checkpoint
    from training.nets.pew import PewNetConfig

    root = tmp_path_factory.mktemp("bench_models")
    nets = {
        "pew": PewNetConfig.preset("tiny").to_dict(),
        "ll": {"hidden": LL_HIDDEN},
        "hl": {"hidden": [32, 16]},
    }
    done = []
    for role, net in nets.items():
        ckpt = save_fresh_checkpoint(root / f"{role}.pt", role, SPEC, net)
        module, spec, state = load_checkpoint(ckpt)
        done.append(export_network(module, state, role=role, spec=spec, source=ckpt,
                                   out_path=root / f"{role}.onnx",
                                   options=ExportOptions(samples=8)))  # fmt: skip
    write_manifest(root, done)
    return root


@pytest.fixture(scope="module")
def quick(models_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("bench_out")
    # Non-default loop settings, which must reach the runtime (and the report).
    (out / "runtime.toml").write_text("[loops]\nll_prewarm_s = 0.003\ncpus = [0]\n")
    argv = ["--models", str(models_dir), "--quick", "--duration", "4", "--warmup", "1.5",
            "--json", str(out / "b.json"), "--md", str(out / "b.md"), "--png", str(out / "b.png"),
            "--extras-dir", str(out / "extras"),
            "--runtime-config", str(out / "runtime.toml"), "--trace"]  # fmt: skip
    assert bench_cli.main(argv) == 0
    result = json.loads((out / "b.json").read_text())
    result["_out"] = str(out)
    return result


def test_quick_bench_models_have_sane_figures(quick: dict[str, Any]) -> None:
    rows = {r["name"]: r for r in quick["models"]}
    assert {"pew", "hl", "ll", "pew.int8"} <= set(rows)  # the int8 variant was added
    for r in rows.values():
        for key in ("name", "dtype", "ort_p50_us", "ort_p99_us", "torch_p50_us", "gflops",
                    "peak_fraction"):  # fmt: skip
            assert key in r
        assert 0 < r["ort_p50_us"] <= r["ort_p99_us"] <= r["ort_max_us"]
        assert r["gflops"] > 0 and r["peak_fraction"] > 0
        # (FLOPs / p50) / peak, as documented: a ratio of two timings, so no bound on it here.
        achieved = r["gflops"] / (r["ort_p50_us"] * 1e-6)
        assert r["peak_fraction"] == pytest.approx(achieved / quick["peak"]["peak_gflops"])
    assert rows["ll"]["torch_p50_us"] > 0  # the checkpoint sits beside the ONNX file
    assert rows["pew.int8"]["dtype"] == "int8" and rows["pew.int8"]["torch_p50_us"] is None
    assert quick["peak"]["peak_gflops"] > 0.5
    assert quick["threads"]["ort_intra_op_threads"] == 1


def test_quick_bench_e2e_and_loops(quick: dict[str, Any]) -> None:
    e2e, rtt = quick["e2e"], quick["zenoh_rtt"]
    assert e2e["n"] > 0 and e2e["p50_us"] <= e2e["p99_us"] <= e2e["max_us"]
    assert 0 < rtt["p50_us"] <= rtt["p99_us"]
    # Scans answered by a command with their stamp (how many, and how fast, depends on the
    # machine's load: benchmark figures, docs/bench.md).
    assert 0 < e2e["n"] <= e2e["scans"]
    # The default decisions (navigation.decisions = "subgoal-end") run PEW and HL inside the
    # LL's ticks: the LL is the only loop, and the decisions' inference shows in its ticks.
    assert set(quick["loops"]) == {"ll"}
    assert quick["e2e_detail"]["inference_ms"]["pew_p50_ms"] > 0  # PEW ran, for decisions
    for name in quick["loops"]:
        loop = quick["loops"][name]
        assert {"rate_hz", "jitter_p99_us", "overruns"} <= set(loop)
        # The rate is a benchmark figure (docs/bench.md): a starved CPU slows the loop, and
        # nothing lets it run ahead of its deadlines.
        assert 0 < loop["rate_hz"] <= 1.5 * loop["target_hz"]
        assert loop["overruns"] >= 0 and loop["jitter_p99_us"] >= 0
    process = quick["e2e_detail"]["process"]
    assert process["peak_rss_mb"] >= process["rss_mb"] * 0.99 > 10
    assert process["cpu_percent"] > 0
    machine = quick["machine"]
    assert machine["cores"] >= 1 and machine["cpu_model"]
    assert {"onnxruntime", "numpy", "eclipse-zenoh", "torch"} <= set(machine["versions"])
    detail = quick["e2e_detail"]
    assert detail["runtime_loops"]["ll_prewarm_s"] == 0.003
    assert detail["runtime_loops"]["cpus"] == [0]
    # The sleeper woke through the window (how often it managed to is the machine's load).
    floor = detail["wakeup_floor"]
    assert floor["n"] > 0
    assert 0 <= floor["p50_us"] <= floor["p99_us"] <= floor["max_us"]
    # --trace: the runtime's stage timestamps came back and were joined with the bench's.
    trace = detail["tick_trace"]
    # Only ticks that ran the LL network are traced: how many depends on how often the tiny HL
    # picks rotations, which load changes (6 of ~60 once, on a loaded box), so no fraction of
    # e2e["n"] is implied. Every joined tick is one of the traced ones.
    assert "error" not in trace and 0 <= trace["n"] <= trace["of"]
    if trace["n"]:  # ticks that ran the LL network (the tiny HL may choose rotations only)
        assert len(trace["stages"]) == 9
        assert all(row["p50_us"] >= 0 for row in trace["stages"].values())
        assert 0 < trace["in_runtime"]["p50_us"] < e2e["max_us"]
    out = Path(quick["_out"])
    md = (out / "b.md").read_text()
    assert ("Where a scan's time goes" in md) == bool(trace["n"])
    assert "## End to end" in md and "wake-up floor" in md and "ll_prewarm_s = 0.003" in md
    assert (out / "b.png").stat().st_size > 10_000


def test_ll_flops_equal_the_analytic_count(models_dir: Path) -> None:
    d = SPEC.ll_obs_dim
    layers = [(d, LL_HIDDEN), (LL_HIDDEN, LL_HIDDEN), (LL_HIDDEN, LL_HIDDEN), (LL_HIDDEN, 2)]
    analytic = 2 * sum(i * o for i, o in layers)
    counted = bench_models.onnx_flops(models_dir / "ll.onnx")
    assert counted is not None
    assert counted["flops"] == pytest.approx(analytic, rel=0.01)


def test_models_without_torch_have_null_torch_columns(
    models_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(bench_models, "torch", None)
    models = [m for m in bench_models.manifest_models(models_dir) if m.role == "ll"]
    rows = bench_models.time_models(models, SPEC, rounds=1, budget_s=0.05)
    assert rows[0]["torch_p50_us"] is None and rows[0]["ort_p50_us"] > 0
    assert bench_models.thread_settings(1)["torch_available"] is False


def test_e2e_module_is_torch_free() -> None:
    code = (
        "import sys; sys.modules['torch'] = None; sys.modules['pybullet'] = None\n"
        "import benchmarks.bench_e2e\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_proc_sample_reads_cpu_and_peak_rss() -> None:
    a = proc_sample(os.getpid())
    sum(i * i for i in range(200_000))  # some CPU
    b = proc_sample(os.getpid())
    assert b.cpu_s is not None and b.cpu_s >= a.cpu_s > 0
    assert b.hwm_kb >= b.rss_kb > 0
    assert cpu_percent(a, b) is not None


@pytest.mark.parametrize(
    ("argv", "code", "says"),
    [
        (["--models", "/no/such/dir"], 2, "no such directory"),
        (["--models", "."], 1, "manifest.json"),
        (["--models", ".", "--duration", "-1"], 2, "--duration must be > 0"),
        (["--models", ".", "--against", "robot"], 2, "invalid choice"),
        (["--models", ".", "--runtime-config", "/no/such.toml"], 2, "cannot read config"),
        ([], 2, "--models"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(
    argv: list[str], code: int, says: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    argv = [str(tmp_path) if a == "." else a for a in argv]
    assert bench_cli.main(argv) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pew-nav bench: error:") and says in err[0]


def test_bench_is_a_pew_nav_subcommand() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "pew_runtime.cli.dispatch", "bench", "--models", "/no/such/dir"],
        cwd=REPO, capture_output=True, text=True,
    )  # fmt: skip
    assert proc.returncode == 2 and "no such directory" in proc.stderr


def test_the_hl_env_profile_finds_the_functions_it_names() -> None:
    """``bench_hl_env --profile`` attributes time by function name; a rename would silently
    read 0 %. The cast and LL names must take time in a real env step, and onnxruntime's
    session run must appear under the name the table uses."""
    import cProfile
    import pstats

    import numpy as np
    import onnxruntime as ort

    from benchmarks.bench_hl_env import PROFILE_PARTS, profile_line
    from sim_bridge.worlds.catalog import load_world
    from training.envs.hl import HLEnvConfig, HLVecEnv
    from training.methods import actor_policy
    from training.worlds.nav_worlds import NavWorld

    worlds = [NavWorld(load_world("val-00"), DEFAULT_SPEC)]
    env = HLVecEnv(HLEnvConfig(n_envs=3), actor_policy(Path("models/ll.pt")), worlds=worlds)
    env.reset(seed=0)
    line = profile_line(env, np.random.default_rng(0), steps=2)
    shares = {k.strip(): float(v) for k, v in re.findall(r"([A-Za-z ]+?)\s+(\d+)%", line)}
    # Named in the line: their functions were found and took time (their shares are figures).
    assert {"lidar cast", "LL forward"} <= shares.keys(), line
    assert "of 3 robots move per LL tick" in line
    # The compiled loop (a CompiledMLP LL) spends its time in the one kernel.
    compiled = actor_policy(Path("models/ll.pt"), compiled=True)
    env = HLVecEnv(HLEnvConfig(n_envs=3), compiled, worlds=worlds)
    env.reset(seed=0)
    env.step(np.zeros(3, dtype=np.int64))  # numba compiles (or loads its cache) outside
    line = profile_line(env, np.random.default_rng(0), steps=2)
    shares = {k.strip(): float(v) for k, v in re.findall(r"([A-Za-z() ]+?)\s+(\d+)%", line)}
    assert "subgoal loop (compiled)" in shares, line  # attributed by name, not a time share

    session = ort.InferenceSession(str(Path("models/ll.onnx")), providers=["CPUExecutionProvider"])
    feed = {session.get_inputs()[0].name: np.zeros((1, DEFAULT_SPEC.ll_obs_dim), np.float32)}
    prof = cProfile.Profile()
    prof.runcall(session.run, None, feed)
    names = {(file, name) for file, _, name in pstats.Stats(prof).stats}
    assert PROFILE_PARTS["PEW inference"] in names, sorted(names)


def test_the_hl_env_bench_refuses_bad_arguments_and_revisions(tmp_path: Path, capsys) -> None:
    """``bench_hl_env``: unknown methods, a models directory without the LL or PEW file, an
    old tree that is no copy of the project, and a revision git cannot read each stop with one
    line that says what to pass instead."""
    from benchmarks import bench_hl_env

    for argv, says in [
        (["--methods", "hl-lidar,nope"], "unknown nope"),
        (["--models", str(tmp_path)], "no ll.pt"),
        (["--old-tree", str(tmp_path)], "holds no copy of the project"),
    ]:
        with pytest.raises(SystemExit) as stop:
            bench_hl_env.main(argv)
        assert stop.value.code == 2
        assert says in capsys.readouterr().err
    with pytest.raises(SystemExit, match="pass --old-tree DIR"):
        bench_hl_env.old_tree("0000000", tmp_path)


@pytest.mark.slow
def test_the_hl_env_bench_runs_the_old_revision_beside_the_new_path(capsys) -> None:
    """One short round of ``bench_hl_env`` on hl-lidar: the old revision's own code starts in
    its child process and both paths report decisions/s and a ratio."""
    from benchmarks import bench_hl_env

    assert bench_hl_env.main(["--methods", "hl-lidar", "--rounds", "1", "--steps", "1"]) == 0
    line = next(s for s in capsys.readouterr().out.splitlines() if s.startswith("hl-lidar"))
    assert re.search(r"old\s+\d+\.\d decisions/s\s+new\s+\d+\.\d \(\d+\.\d\dx old\)", line), line
