"""sim_bridge's ``pew-nav`` subcommands (entry-point group ``pew_nav.commands``)."""

from pew_runtime.cli.args import Command

world = Command("show, draw and list worlds", "sim", "sim_bridge.worlds.cli:main")
sim = Command("run the pybullet robot bridge over zenoh", "sim", "sim_bridge.bridge.cli:main")
demo = Command(
    "bridge + runtime over loopback zenoh: drive to a goal", "sim", "sim_bridge.stack.demo:main"
)
