"""Every benchmark of the project, in one package (``pew-nav bench`` and the scripts).

``pew-nav bench`` is :mod:`benchmarks.bench_cli`: the model table (:mod:`benchmarks.bench_models`,
torch optional) and the end-to-end run of ``pew-nav run`` between processes
(:mod:`benchmarks.bench_e2e`, torch-free). The other modules are scripts that print measured
figures (``docs/bench.md`` and the docs that quote them say what each one measured); each runs
as ``python -m benchmarks.NAME`` or ``python benchmarks/NAME.py``.

Shared pieces live where their other users can reach them: calls are timed by the one
interleaved timer, ``export.timing`` (the export pipeline times fp32 against int8 with it), and
processes are started, waited for and stopped by ``sim_bridge.stack.launch``. This package is the
top layer: it may import every other package, and none imports it (``pew_runtime.cli.dispatch``
names ``benchmarks.bench_cli`` by string only, imported when ``pew-nav bench`` runs).
"""
