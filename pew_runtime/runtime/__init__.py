"""The onboard runtime: sensor streams in, PEW -> HL -> LL, wheel commands out.

A package along the runtime's seams (``docs/design.md``):

* :mod:`~pew_runtime.runtime.inputs`: the input streams (``Sample``, ``Stream``, ``Inputs``),
  decoding and validation in the delivering thread; no transport.
* :mod:`~pew_runtime.runtime.core`: the real-time runtime, its ticks and threads (``Runtime``).
* :mod:`~pew_runtime.runtime.lockstep`: the simulator-driven step order (``Lockstep``,
  ``SimSchedule``).
* :mod:`~pew_runtime.runtime.diagnostics`: what the runtime reports (snapshot, DiagnosticArray).
* :mod:`~pew_runtime.runtime.navigator`, :mod:`~pew_runtime.runtime.goals`,
  :mod:`~pew_runtime.runtime.commands`: the navigation state, goal intake and wheel commands.
* zenoh bindings live beside the transport, in :mod:`pew_runtime.zenoh_runtime`.

``from pew_runtime.runtime import X`` keeps working for every name below.
"""

from pew_runtime.runtime.commands import CommandOutput, Outputs
from pew_runtime.runtime.core import (
    DWA_ROLES,
    LIDAR_ROLES,
    ROLES,
    ModelLike,
    Runtime,
)
from pew_runtime.runtime.diagnostics import DIAGNOSTIC_PREFIX
from pew_runtime.runtime.goals import GoalIntake
from pew_runtime.runtime.inputs import Inputs, Sample, Stream, ValidArrivals
from pew_runtime.runtime.lockstep import Lockstep, SimSchedule
from pew_runtime.runtime.navigator import GOAL_ACTION, ActiveSubgoal, Navigator, NavState
from pew_runtime.zenoh_runtime import OUTPUT_TOPICS, ZenohOutputs, zenoh_runtime

__all__ = [
    "DIAGNOSTIC_PREFIX",
    "DWA_ROLES",
    "GOAL_ACTION",
    "LIDAR_ROLES",
    "OUTPUT_TOPICS",
    "ROLES",
    "ActiveSubgoal",
    "CommandOutput",
    "GoalIntake",
    "Inputs",
    "Lockstep",
    "ModelLike",
    "NavState",
    "Navigator",
    "Outputs",
    "Runtime",
    "Sample",
    "SimSchedule",
    "Stream",
    "ValidArrivals",
    "ZenohOutputs",
    "zenoh_runtime",
]
