"""The demo drives the shipped models through bridge + runtime processes over loopback zenoh."""

import json
import multiprocessing
import os
from pathlib import Path

import pytest

from sim_bridge.stack.demo import ENDED, main

MODELS = Path(__file__).resolve().parents[1] / "models"


def test_demo_short_distance_writes_json_and_picture(tmp_path):
    out, png = tmp_path / "demo.json", tmp_path / "demo.png"
    rc = main(
        [
            "--world",
            "test-b",
            "--distance",
            "2-3",
            "--seed",
            "0",
            "--models",
            str(MODELS),
            "--json",
            str(out),
            "--png",
            str(png),
            "--time-limit",
            "30",
        ]
    )
    assert rc == 0
    result = json.loads(out.read_text())
    assert result["outcome"] in ENDED
    assert 2.0 <= result["euclidean_m"] <= 3.0 and result["geodesic_m"] >= result["euclidean_m"]
    for key in ("start", "goal", "path_length_m", "time_s", "subgoals", "ll_ticks", "ll_overruns"):
        assert key in result
    # Lockstep: one command per 0.1 s of sim time, give or take the episode's edges.
    assert abs(result["ll_ticks"] - result["time_s"] / 0.1) <= 2
    assert png.stat().st_size > 10_000


def test_demo_bad_arguments(tmp_path, capsys):
    assert main(["--world", "nowhere", "--models", str(MODELS)]) == 1
    assert "unknown world" in capsys.readouterr().err
    assert main(["--models", str(tmp_path)]) == 1
    assert "no exported models" in capsys.readouterr().err


def test_demo_hands_its_runtime_config_to_the_runtime(tmp_path, capsys):
    assert main(["--models", str(MODELS), "--runtime-config", str(tmp_path / "none.toml")]) == 1
    assert "no runtime config" in capsys.readouterr().err
    # A config the runtime refuses stops the demo with the runtime's own reason: it got there.
    bad = tmp_path / "bad.toml"
    bad.write_text('[navigation]\nshield = "maybe"\n')
    argv = ["--world", "test-b", "--distance", "2-3", "--models", str(MODELS)]
    assert main([*argv, "--runtime-config", str(bad), "--png", str(tmp_path / "d.png")]) == 1
    assert "navigation.shield" in capsys.readouterr().err


def _spin() -> None:
    while True:
        pass


@pytest.mark.slow
def test_a_lockstep_demo_repeats_bit_for_bit_beside_a_cpu_hog(tmp_path):
    """Lockstep means the same run every time: the same command gives the same subgoals, path
    and sim time, quiet or with every core busy (wall-clock timing must reach no decision)."""

    def run(name: str) -> dict:
        out = tmp_path / f"{name}.json"
        argv = ["--world", "test-c", "--distance", "8-10", "--seed", "0", "--models", str(MODELS)]
        assert main([*argv, "--json", str(out), "--png", str(tmp_path / f"{name}.png")]) == 0
        result = json.loads(out.read_text())
        result.pop("wall_s")
        return result

    quiet = run("quiet")
    hogs = [multiprocessing.Process(target=_spin, daemon=True) for _ in range(os.cpu_count() or 2)]
    for hog in hogs:
        hog.start()
    try:
        loaded = [run(f"loaded-{i}") for i in range(3)]
    finally:
        for hog in hogs:
            hog.terminate()
    assert quiet["outcome"] in ENDED and len(quiet["subgoals"]) > 3
    for result in loaded:
        # Sim time is a difference of two clock readings whose last bits depend on how long the
        # bridge ran before the episode: equal within rounding. Everything else to the bit.
        assert result.pop("time_s") == pytest.approx(quiet["time_s"], abs=1e-9)
        assert result == {k: v for k, v in quiet.items() if k != "time_s"}
