"""The model roles, in one table: what each network is, in a checkpoint and in an ONNX file.

A role names what a network does (``pew``, ``hl``, ``ll``, the ablations and baselines). The
trainer writes it into each checkpoint, the exporter into each ONNX file's metadata and the
manifest, and the runtime refuses a file of another role. Everything that lists roles reads
them from here: ``training.nets.checkpoint.ROLES`` (the trained ones, for the model card),
``pew_runtime.contract.models.MODEL_ROLES`` (the exported ones, as each file's ``doc_string``), the
exporter's int8 set and the runtime's model sets. The I/O each role must have under a spec is
:func:`pew_runtime.contract.models.role_io`.

This module is plain data (no numpy, no onnxruntime) so any layer can import it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Role:
    name: str
    # What the exported ONNX file is, with its inputs and outputs (the file's doc_string).
    onnx: str
    # What a training checkpoint of this role is (the model card); None: never trained on its
    # own (rgb-features is cut out of a PEW checkpoint at export).
    checkpoint: str | None
    # Whether ``pew-nav export --int8`` also writes an int8 model (the MLPs do not get faster:
    # ``benchmarks/bench_export.py --quant-variants`` times them; docs/results.md, "int8").
    int8: bool = False


_TABLE = (
    Role(
        "pew",
        onnx="PEW perception model: rgb + occupancy -> pew (B, 9, 5) [S, d1, d2, th1, th2]",
        checkpoint="PEW perception model (RGB + occupancy view -> 9x5 PEW values)",
        int8=True,
    ),
    Role(
        "rgb-features",
        onnx="ResNet trunk of a PEW model, global-average-pooled: rgb -> features (B, C)",
        checkpoint=None,
        int8=True,
    ),
    Role(
        "ll",
        onnx="low-level DDPG actor: obs -> wheel_speeds (B, 2) rad/s",
        checkpoint="low-level DDPG actor (beams, subgoal, wheel speeds -> wheel speeds)",
    ),
    Role(
        "hl",
        onnx="high-level DQN with PEW: obs -> q_values (B, n_actions), action (B,) int64",
        checkpoint="high-level DQN with PEW (beams, goal, PEW -> 23 Q-values)",
    ),
    Role(
        "hl-lidar",
        onnx="ablation HL without PEW: obs -> q_values, action",
        checkpoint="ablation: high-level DQN without PEW",
    ),
    Role(
        "hl-lidar-rgb",
        onnx="ablation HL with RGB features: obs -> q_values, action",
        checkpoint="ablation: high-level DQN with ResNet18 RGB features",
    ),
    Role(
        "ddpg-flat",
        onnx="baseline flat DDPG to the final target: obs -> wheel_speeds (B, 2) rad/s",
        checkpoint="baseline (Tai et al. 2017): flat DDPG to the final target",
    ),
    Role(
        "ddqn-discrete",
        onnx="baseline Double DQN with discrete actions: obs -> q_values, action",
        checkpoint="baseline (Marchesini & Farinelli 2020): Double DQN, 5 discrete actions",
    ),
)

# name -> Role, in the order above (the order "known: ..." messages list them in).
ROLES: dict[str, Role] = {role.name: role for role in _TABLE}

# The model sets the onboard runtime drives: the paper's method; the Lidar + Target ablation,
# whose HL sees [beams || goal polar] only (no PEW model, no camera needed); and, with
# navigation.controller = "dwa", the classical controller in the LL role (pew_runtime.contract.dwa),
# the goal itself as the one subgoal (no PEW, no HL, no model files).
PEW_HRL_ROLES = ("pew", "hl", "ll")
LIDAR_ROLES = ("hl-lidar", "ll")
DWA_ROLES = ("ll",)

INT8_ROLES = tuple(r.name for r in _TABLE if r.int8)
TRAINED_ROLES = {r.name: r.checkpoint for r in _TABLE if r.checkpoint is not None}
EXPORTED_ROLES = {r.name: r.onnx for r in _TABLE}
