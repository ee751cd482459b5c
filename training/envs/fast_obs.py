"""The LL observation for a batch of robots in one numba call: the training envs' per-tick hot path.

Every control tick of the HL, LL and flat training envs builds ``ll_observation(scans[idx],
polar(poses[idx], targets[idx]), wheels[idx])`` (``pew_runtime.contract.observation``) for the
robots still
driving. Those are some twenty small numpy calls (gathers, cleaning, pooling, the frame change,
concatenation, casts) on a (16, 360) scan, a large part of an ``hl-lidar`` env step in a
profile. This kernel does the same arithmetic in one pass.

It is the runtime's definition, not a second one: the sector minimum comes first, as in
``pew_runtime.contract.observation.LLObservationBuffer`` (clamping is monotone, so the clamped
NaN-ignoring minimum of a sector's raw beams is the minimum of its cleaned beams), then the same
float32 division; the subgoal's polar coordinates in the same float64 operations, in the same
order, rounded to float32 once. Beams and wheel speeds are bit-identical to the numpy path;
distance and bearing agree to within one float32 rounding step, since numpy's vectorised cosine
and sine may differ from libm's by an ulp (tested on random scans with NaN, inf and out-of-range
readings).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from pew_runtime.contract.spec import Spec


# No fastmath: contracting the frame change into fused multiply-adds would change its rounding.
@nb.njit(cache=True)
def ll_rows(
    scans: np.ndarray,
    poses: np.ndarray,
    targets: np.ndarray,
    wheels: np.ndarray,
    idx: np.ndarray,
    group: int,
    range_min: np.float32,
    range_max: np.float32,
    out: np.ndarray,
) -> None:
    policy = out.shape[1] - 4
    for row in range(idx.shape[0]):
        k = idx[row]
        for s in range(policy):
            m = range_max  # a sector of NaN (no return) reads range_max, as clean_ranges says
            for b in range(s * group, (s + 1) * group):
                r = scans[k, b]
                if r < m:  # False for NaN; +inf never wins over range_max
                    m = r
            if m < range_min:  # too close (and -inf) -> range_min
                m = range_min
            out[row, s] = m / range_max
        dx = targets[k, 0] - poses[k, 0]
        dy = targets[k, 1] - poses[k, 1]
        c, s_ = math.cos(poses[k, 2]), math.sin(poses[k, 2])
        lx = c * dx + s_ * dy
        ly = -s_ * dx + c * dy
        out[row, policy] = math.hypot(lx, ly)
        out[row, policy + 1] = math.atan2(ly, lx)
        out[row, policy + 2] = wheels[k, 0]
        out[row, policy + 3] = wheels[k, 1]


def ll_observation_rows(
    scans: np.ndarray,
    poses: np.ndarray,
    targets: np.ndarray,
    wheels: np.ndarray,
    idx: np.ndarray,
    spec: Spec,
) -> np.ndarray:
    """``ll_observation(scans[idx], polar(poses[idx], targets[idx]), wheels[idx], spec)``:
    (len(idx), ll_obs_dim) float32. ``scans`` (n, beams) float32, ``poses`` (n, 3), ``targets``
    and ``wheels`` (n, 2), all indexed by ``idx``."""
    lidar = spec.lidar
    if scans.shape[-1] != lidar.beams:
        raise ValueError(f"scans have {scans.shape[-1]} beams, spec expects {lidar.beams}")
    out = np.empty((len(idx), spec.ll_obs_dim), dtype=np.float32)
    ll_rows(
        np.ascontiguousarray(scans, dtype=np.float32),
        np.ascontiguousarray(poses, dtype=np.float64),
        np.ascontiguousarray(targets, dtype=np.float64),
        np.ascontiguousarray(wheels, dtype=np.float64),
        np.ascontiguousarray(idx, dtype=np.int64),
        lidar.beams // lidar.policy_beams,
        np.float32(lidar.range_min),
        np.float32(lidar.range_max),
        out,
    )
    return out
