"""A teacher's tour of a house: the history a local robot leaves when it drives through every
room once.

Waypoints cover the free floor (farthest-point sampling of the traversable cells until every
one lies within ``spacing_m / 2`` of a waypoint); the robot visits them in
greedy nearest-first order by geodesic distance, drives between them on the any-angle shortest
path with a view every ``step_m``, heading along the path, and turns once around at each waypoint
(a view every ``turn_deg``). The paper cuts a teacher's history to the part between its start
and goal; a tour is the long history those parts are cut from, and what the object-map
figures of ``docs/object_map.md`` are measured on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from connav.data.episodes import any_angle_path, resample_path
from connav.errors import ConnavError
from connav.world.navgrid import NavGrid


@dataclass(frozen=True)
class TourConfig:
    spacing_m: float = 2.5
    step_m: float = 0.25
    turn_deg: float = 45.0


def _waypoints(nav: NavGrid, spacing_m: float, rng: np.random.Generator) -> np.ndarray:
    """``(W, 2)`` cells: farthest-point sampling (Euclidean) of the traversable cells until
    every traversable cell lies within ``spacing_m / 2`` of a waypoint."""
    cells = np.argwhere(nav.traversable)
    if len(cells) == 0:
        raise ConnavError("the scene has no traversable cell to tour")
    xy = nav.grid.cell_to_world(cells)
    chosen = [int(rng.integers(len(cells)))]
    d = np.hypot(*(xy - xy[chosen[0]]).T)
    while d.max() > spacing_m / 2:
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.hypot(*(xy - xy[k]).T))
    return cells[chosen]


def teacher_tour(nav: NavGrid, seed: int, config: TourConfig | None = None) -> np.ndarray:
    """``(K, 3)`` world poses ``x, y, yaw`` of the tour's views (seeded)."""
    cfg = config or TourConfig()
    rng = np.random.default_rng([seed, 0x70])
    way = _waypoints(nav, cfg.spacing_m, rng)
    turns = round(360.0 / cfg.turn_deg)
    here = way[0]
    left = list(range(1, len(way)))
    poses: list[np.ndarray] = []
    yaw = float(rng.uniform(-math.pi, math.pi))
    while True:
        xy = nav.grid.cell_to_world(here[None])[0]
        spin = yaw + np.radians(cfg.turn_deg) * np.arange(turns)
        poses.append(np.stack([np.full(turns, xy[0]), np.full(turns, xy[1]), spin], axis=1))
        if not left:
            break
        field = nav.distance_field(xy[None], "any")
        dist = np.array([field[way[i][0], way[i][1]] for i in left])
        if not np.isfinite(dist).any():
            break  # the rest is not reachable from here
        k = int(np.argmin(dist))
        nxt = way[left.pop(k)]
        points = any_angle_path(nav, xy, nav.grid.cell_to_world(nxt[None])[0])
        leg = resample_path(points, cfg.step_m, yaw)
        if len(leg) > 1:
            poses.append(leg[1:])
            yaw = float(leg[-1, 2])
        here = nxt
        left = [i for i in left if np.isfinite(field[way[i][0], way[i][1]])]
    out = np.concatenate(poses)
    out[:, 2] = np.arctan2(np.sin(out[:, 2]), np.cos(out[:, 2]))
    return out
