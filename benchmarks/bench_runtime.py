"""End-to-end latency of the onboard runtime: a thin wrapper of ``pew-nav bench --only e2e``.

    .venv/bin/python benchmarks/bench_runtime.py                      # models/, 30 s
    .venv/bin/python benchmarks/bench_runtime.py --duration 60 --json e2e.json
    .venv/bin/python benchmarks/bench_runtime.py --quick              # 5 s

The measurement (a process as the robot, ``pew-nav run``, an echo process answering scan
copies 50 ms after the real ones, for the zenoh round trip of the same payloads at the same
gaps) is ``benchmarks/bench_e2e.py`` (torch-free), and the command ``benchmarks/bench_cli.py``.
Every option of ``pew-nav bench`` is accepted; ``--models`` defaults to ``models/``. Figures and
how to read them: ``docs/bench.md``.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from benchmarks.bench_cli import main as bench_main  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if "--models" not in args:
        args = ["--models", str(REPO / "models"), *args]
    if "--only" not in args:
        args = ["--only", "e2e", *args]
    return bench_main(args)


if __name__ == "__main__":
    sys.exit(main())
