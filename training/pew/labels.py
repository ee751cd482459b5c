"""Ground-truth PEW values (paper section III-A), computed from the runtime's own occupancy view.

For a view (1 = free), the five values are

* ``S = N_f / N_t``: the free fraction of the window;
* ``d1 >= d2``: eigenvalues of the covariance of free-cell coordinates (in cells), divided by
  ``N^2 / 6`` and clipped to [0, 1]. ``N^2 / 6`` is the variance of cells spread evenly along
  the window's diagonal, the largest a thin free strip can reach, so an empty window gives
  ``d1 = d2 = 0.5`` and a one-cell diagonal corridor ``d1 ~ 1``. Only free space shaped like two
  blobs in opposite corners exceeds it, and is clipped;
* ``th1, th2`` in [0, pi): angles of the eigenvectors of ``d1`` and ``d2`` to the view's x axis
  (robot forward). An eigenvector's sign is arbitrary, hence the half-turn range.

All five are 0 when the subgoal lies inside an obstacle or no cell is free.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from pew_runtime.contract.observation import grid_subgoals, occupancy_view, to_world_frame
from pew_runtime.contract.spec import Spec

PEW_NAMES = ("S", "d1", "d2", "th1", "th2")


def eigen_scale(cells: int) -> float:
    return cells * cells / 6.0


def pew_from_views(views: np.ndarray) -> np.ndarray:
    """Views (..., N, N) with 1 = free -> PEW values (..., 5) float32, vectorised over the batch."""
    v = np.asarray(views, dtype=np.float64)
    n_cells = v.shape[-1]
    idx = np.arange(n_cells, dtype=np.float64)
    n_free = v.sum(axis=(-2, -1))
    safe = np.maximum(n_free, 1.0)
    # First and second moments of the free cells' (i, j) coordinates, from marginal sums.
    row = v.sum(axis=-1)  # (..., N) free count per i
    col = v.sum(axis=-2)  # (..., N) free count per j
    mean_i = (row @ idx) / safe
    mean_j = (col @ idx) / safe
    var_i = (row @ (idx * idx)) / safe - mean_i**2
    var_j = (col @ (idx * idx)) / safe - mean_j**2
    cov_ij = np.einsum("...ij,i,j->...", v, idx, idx) / safe - mean_i * mean_j
    # Closed-form eigen-decomposition of the symmetric 2x2 covariance.
    half_trace = 0.5 * (var_i + var_j)
    radius = np.sqrt(np.maximum(0.25 * (var_i - var_j) ** 2 + cov_ij**2, 0.0))
    d1 = np.maximum(half_trace + radius, 0.0)
    d2 = np.maximum(half_trace - radius, 0.0)
    th1 = np.mod(0.5 * np.arctan2(2.0 * cov_ij, var_i - var_j), math.pi)
    th2 = np.mod(th1 + math.pi / 2, math.pi)
    scale = eigen_scale(n_cells)
    out = np.stack(
        [
            n_free / (n_cells * n_cells),
            np.clip(d1 / scale, 0, 1),
            np.clip(d2 / scale, 0, 1),
            th1,
            th2,
        ],
        axis=-1,
    )
    out[n_free == 0] = 0.0
    return out.astype(np.float32)


def subgoal_positions(pose: np.ndarray, spec: Spec) -> np.ndarray:
    """World positions (..., n_grid, 2) of the grid subgoals for robot pose(s) (..., 3)."""
    return to_world_frame(np.asarray(pose, dtype=np.float64), grid_subgoals(spec))


def pew_labels(
    poses: np.ndarray,
    cast: Callable[[np.ndarray], np.ndarray],
    is_blocked: Callable[[np.ndarray], np.ndarray],
    spec: Spec,
) -> np.ndarray:
    """PEW labels (B, n_grid, 5) for robot poses (B, 3).

    ``cast(poses (M, 3)) -> ranges (M, beams)`` is the lidar (the fast backend's, in training);
    ``is_blocked(xy (M, 2)) -> bool (M,)`` says whether a point is inside an obstacle or outside
    the world. The lidar is cast from each subgoal with the robot's heading, so the view's x
    axis, and with it ``th1``/``th2``, stays the robot's forward direction.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    n_grid = spec.subgoals.n_grid
    xy = subgoal_positions(poses, spec).reshape(-1, 2)
    yaw = np.repeat(poses[:, 2], n_grid)
    ranges = cast(np.column_stack([xy, yaw]))
    views = occupancy_view(ranges, spec.lidar, spec.occupancy)
    labels = pew_from_views(views)
    labels[np.asarray(is_blocked(xy), dtype=bool)] = 0.0
    return labels.reshape(len(poses), n_grid, 5)
