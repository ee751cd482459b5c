"""The onboard node's ``pew-nav`` subcommands (entry-point group ``pew_nav.commands``)."""

from pew_runtime.cli.args import Command

run = Command("run the onboard runtime", "runtime", "pew_runtime.node.run_cli:main")
replay = Command(
    "replay a recorded bag in lockstep, compare", "runtime", "pew_runtime.node.replay_cli:main"
)
doctor = Command(
    "listen to a live robot and check it against a profile / config",
    "runtime",
    "pew_runtime.node.doctor:main",
)
