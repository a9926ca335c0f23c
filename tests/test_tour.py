"""The teacher's tour: it stays on free floor, moves in steps no longer than one move,
turns once around at each waypoint, covers the floor, and is seeded."""

from __future__ import annotations

import numpy as np

from connav.data.tour import TourConfig, _waypoints, teacher_tour


def test_tour_moves_on_free_floor_in_short_steps(house) -> None:  # type: ignore[no-untyped-def]
    nav = house.nav
    poses = teacher_tour(nav, 0)
    assert nav.is_traversable(poses[:, :2]).all()
    step = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    assert step.max() <= 0.25 + 1e-6
    turns = np.abs(np.angle(np.exp(1j * np.diff(poses[:, 2]))))
    spins = step < 1e-9
    assert (np.isclose(turns[spins], np.pi / 4, atol=1e-6)).mean() > 0.8


def test_tour_covers_the_floor_and_is_seeded(house) -> None:  # type: ignore[no-untyped-def]
    nav = house.nav
    poses = teacher_tour(nav, 3)
    free = nav.grid.cell_to_world(np.argwhere(nav.traversable))
    gap = np.min(np.hypot(*(free[:, None, :] - poses[None, ::4, :2]).transpose(2, 0, 1)), axis=1)
    assert np.percentile(gap, 95) <= 2.0  # every bit of floor passes within ~2 m of a view
    assert np.array_equal(poses, teacher_tour(nav, 3))
    assert not np.array_equal(poses[:50], teacher_tour(nav, 4)[:50])


def test_waypoints_are_spaced(tiny) -> None:  # type: ignore[no-untyped-def]
    nav = tiny.nav
    cfg = TourConfig(spacing_m=1.0)
    way = _waypoints(nav, cfg.spacing_m, np.random.default_rng(0))
    xy = nav.grid.cell_to_world(way)
    free = nav.grid.cell_to_world(np.argwhere(nav.traversable))
    d = np.min(np.hypot(*(free[:, None, :] - xy[None]).transpose(2, 0, 1)), axis=1)
    assert d.max() <= cfg.spacing_m / 2 + 1e-9
