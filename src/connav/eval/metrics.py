"""ObjectNav episode metrics under habitat-lab's names: success, SPL, SoftSPL, distance to goal.

Everything is in metres; positions are world-frame ``(x, y)`` [m]; geodesics are Dijkstra
distances on :class:`~connav.world.navgrid.NavGrid` between cell centres (``"4"``: exact under
4-connected moves of one cell; ``"any"``: the 16-neighbourhood approximation of any-angle
paths, within 2.75 % of the Euclidean length in open space).

The *goal region* is the set of goal cells the caller passes: the cells from which the target
is detectable. Every distance "to the goal" — the shortest path ``l``, ``d_start`` and
``d_end`` — is measured to the **nearest pose from which the target is detectable**, not to
the object itself (habitat-lab's ObjectNav measures to the goal's view points likewise).

For one episode with success ``s ∈ {0, 1}``, path ``x_0 … x_{N-1}`` and goal region ``G``:

* path length ``p = Σ_{i≥1} ‖x_i − x_{i−1}‖₂`` [m] (the sum of segment lengths; 0 for
  ``N < 2``), habitat-lab's ``_agent_episode_distance``;
* ``l`` = the geodesic from the cell of ``x_0`` to the nearest cell of ``G`` [m];
* ``SPL = s · l / max(p, l)`` (Anderson et al. 2018), with ``SPL = s`` when ``l = 0``;
  ``spl`` takes ``l`` under the agent's own 4-connected moves, ``spl_geodesic`` under the
  any-angle geodesic (comparable with habitat-lab, whose ``l`` is the navmesh geodesic);
* ``distance_to_goal`` ``d_end`` = the any-angle geodesic from the cell of ``x_{N-1}`` to the
  nearest cell of ``G`` [m] (0 when the last cell is a goal cell);
* ``SoftSPL = clip(1 − d_end / d_start, 0, 1) · l / max(p, l)`` with ``d_start`` = the
  any-angle geodesic from the cell of ``x_0`` and ``l = d_start`` (habitat-lab's SoftSPL, which
  uses its geodesic start distance for both); ``SoftSPL = 1`` when ``d_start = d_end = 0``.

Because ``l`` is measured between cell centres while ``p`` follows the true positions, ``p``
can fall short of ``l`` (a start off its cell centre, the goal region entered at its edge, a
diagonal path against the 4-connected ``l``): SPL is capped at 1 by the ``max``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from connav.errors import is_int
from connav.world.navgrid import NavGrid

_CONNECTIVITIES = ("4", "any")


def _check_positions(positions_xy: np.ndarray, min_len: int) -> np.ndarray:
    p = np.asarray(positions_xy, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"positions_xy must have shape (N, 2), got {p.shape}")
    if len(p) < min_len:
        raise ValueError(f"positions_xy must hold at least {min_len} position(s), got {len(p)}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions_xy must be finite (found NaN or inf)")
    return p


def _check_goal_cells(nav: NavGrid, goal_cells_rc: np.ndarray) -> np.ndarray:
    g = np.asarray(goal_cells_rc)
    if g.ndim != 2 or g.shape[1] != 2 or len(g) < 1:
        raise ValueError(f"goal_cells_rc must have shape (K, 2) with K >= 1, got {g.shape}")
    if not np.issubdtype(g.dtype, np.integer):
        raise ValueError(f"goal_cells_rc must be integer (row, col) cells, got dtype {g.dtype}")
    g = g.astype(np.int64)
    outside = ~nav.grid.in_bounds(g)
    if np.any(outside):
        raise ValueError(
            f"goal_cells_rc {g[outside][:3].tolist()} lie outside the {nav.grid.shape} grid"
        )
    return g


def _check_distance(name: str, value: float, allow_inf: bool = False) -> float:
    v = float(value)
    if math.isnan(v) or v < 0 or (math.isinf(v) and not allow_inf):
        raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
    return v


def path_length_m(positions_xy: np.ndarray) -> float:
    """The sum of the segment lengths [m] of an ``(N, 2)`` path; 0 for ``N < 2``."""
    p = _check_positions(positions_xy, min_len=0)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def spl(success: bool, shortest_m: float, path_m: float) -> float:
    """Success weighted by path length: ``s · l / max(p, l)``.

    ``shortest_m`` is ``l`` [m], ``path_m`` is ``p`` [m]. 0 on failure (``shortest_m`` may then
    be ``inf``); 1 on success with ``l == 0`` (the start already lies in the goal region).
    Raises ``ValueError`` for negative or non-finite inputs.
    """
    ok = bool(success)
    l_m = _check_distance("shortest_m", shortest_m, allow_inf=not ok)
    p_m = _check_distance("path_m", path_m)
    if not ok:
        return 0.0
    if l_m == 0.0:
        return 1.0
    return l_m / max(p_m, l_m)


def soft_spl(
    shortest_m: float, path_m: float, start_distance_m: float, end_distance_m: float
) -> float:
    """habitat-lab's SoftSPL: ``clip(1 − d_end / d_start, 0, 1) · l / max(p, l)``.

    ``shortest_m`` is ``l`` [m], ``path_m`` is ``p`` [m], ``start_distance_m`` is ``d_start``,
    the geodesic from the start to the goal region [m], and ``end_distance_m`` is ``d_end``,
    the same geodesic (same connectivity) from where the episode ended. habitat-lab uses its
    geodesic start distance for both ``l`` and ``d_start``; :func:`episode_metrics` does the
    same (``shortest_m = start_distance_m``, any-angle), and passing them separately only lets
    a caller measure the efficiency factor with another connectivity.

    Conventions: ``d_end = inf`` (ended where the goal is unreachable) gives progress 0;
    ``d_start = 0`` gives progress 1 if ``d_end = 0`` else 0; ``l = 0`` gives efficiency 1.
    Raises ``ValueError`` for negative or NaN inputs, or infinite ones other than ``d_end``.
    """
    l_m = _check_distance("shortest_m", shortest_m)
    p_m = _check_distance("path_m", path_m)
    d0 = _check_distance("start_distance_m", start_distance_m)
    d1 = _check_distance("end_distance_m", end_distance_m, allow_inf=True)
    if d0 == 0.0:
        progress = 1.0 if d1 == 0.0 else 0.0
    else:
        progress = min(1.0, max(0.0, 1.0 - d1 / d0))
    efficiency = 1.0 if l_m == 0.0 else l_m / max(p_m, l_m)
    return progress * efficiency


def goal_distance_field(nav: NavGrid, goal_cells_rc: np.ndarray, connectivity: str) -> np.ndarray:
    """The geodesic [m] from every cell to the nearest goal cell, ``inf`` where unreachable
    (non-traversable cells included), under ``connectivity`` ``"4"`` or ``"any"``."""
    if connectivity not in _CONNECTIVITIES:
        raise ValueError(f"connectivity must be '4' or 'any', got {connectivity!r}")
    goals = _check_goal_cells(nav, goal_cells_rc)
    return nav.distance_field_cells(goals, connectivity)


@dataclass(frozen=True)
class EpisodeMetrics:
    """One episode's metrics (habitat-lab's names; distances in metres)."""

    success: bool
    spl: float  # l under 4-connected moves
    spl_geodesic: float  # l under the any-angle geodesic
    soft_spl: float  # any-angle d_start, d_end and l
    distance_to_goal: float  # any-angle geodesic from the last position [m]
    path_length_m: float  # p [m]
    steps: int
    shortest_m: float  # 4-connected l [m]
    shortest_geodesic_m: float  # any-angle l = d_start [m]

    def as_dict(self) -> dict[str, bool | float | int]:
        return asdict(self)


def episode_metrics(
    nav: NavGrid,
    goal_cells_rc: np.ndarray,
    positions_xy: np.ndarray,
    success: bool,
    steps: int,
) -> EpisodeMetrics:
    """The metrics of one episode from its ``(N, 2)`` world positions [m] (``N >= 1``, the
    start first) and the ``(K, 2)`` goal cells (where the target is detectable).

    ``success`` is the simulator's verdict and is taken as given; ``steps`` is the number of
    actions. Raises ``ValueError`` on malformed input, when the start cannot reach any goal
    cell (an episode generator must never produce that) or when the last position is not on
    a traversable cell (the positions do not belong to ``nav``).
    """
    p = _check_positions(positions_xy, min_len=1)
    goals = _check_goal_cells(nav, goal_cells_rc)
    if not is_int(steps, numpy=True) or steps < 0:
        raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
    field4 = nav.distance_field_cells(goals, "4")
    field_any = nav.distance_field_cells(goals, "any")
    cells = nav.grid.world_to_cell(p[[0, -1]])
    inside = nav.grid.in_bounds(cells)

    def at(field: np.ndarray, i: int) -> float:
        return float(field[cells[i, 0], cells[i, 1]]) if inside[i] else math.inf

    l4, l_any = at(field4, 0), at(field_any, 0)
    if not (math.isfinite(l4) and math.isfinite(l_any)):
        raise ValueError(
            f"the goal is unreachable from the start ({p[0, 0]:.3f}, {p[0, 1]:.3f}): the start "
            "or every goal cell is off the traversable cells"
        )
    d_end = at(field_any, 1)
    if not math.isfinite(d_end):
        raise ValueError(
            f"the goal is unreachable from the last position ({p[-1, 0]:.3f}, {p[-1, 1]:.3f}): "
            "it is off the traversable cells"
        )
    p_m = path_length_m(p)
    ok = bool(success)
    return EpisodeMetrics(
        success=ok,
        spl=spl(ok, l4, p_m),
        spl_geodesic=spl(ok, l_any, p_m),
        soft_spl=soft_spl(l_any, p_m, l_any, d_end),
        distance_to_goal=d_end,
        path_length_m=p_m,
        steps=int(steps),
        shortest_m=l4,
        shortest_geodesic_m=l_any,
    )
