"""The benchmarks' ``pew-nav`` subcommand (entry-point group ``pew_nav.commands``)."""

from pew_runtime.cli.args import Command

bench = Command(
    "latency benchmark: models, runtime end to end, loops", "export", "benchmarks.bench_cli:main"
)
