"""export's ``pew-nav`` subcommands (entry-point group ``pew_nav.commands``).

``pew-nav train pipeline`` runs every training stage and then the export, so it is registered
here, in the layer that can reach both, under the nested name ``train.pipeline``.
"""

from pew_runtime.cli.args import Command

export = Command(
    "export checkpoints to ONNX with the runtime's contract", "export", "export.cli:main"
)
train_pipeline = Command(
    "every stage: data, PEW, LL, HLs, baselines, export, val evaluation",
    "export",
    "export.train_pipeline:main",
)
