"""training's ``pew-nav`` subcommands (entry-point group ``pew_nav.commands``)."""

from pew_runtime.cli.args import Command

train = Command(
    "generate data, train and evaluate the learned models", "train", "training.cli:main"
)
evaluate = Command(
    "evaluate methods on held-out worlds (Tables I, II)", "train", "training.eval_cli:main"
)
