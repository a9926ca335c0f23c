"""Same seed → same house, same renders, same geodesics: two independent runs compared."""

from __future__ import annotations

import numpy as np

from connav.config import WorldConfig
from connav.world.houses import generate_house
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer


def _world(seed: int) -> tuple[NavGrid, Renderer]:
    cfg = WorldConfig()
    scene = generate_house(seed, cfg)
    return NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m), Renderer(scene)


def test_two_runs_of_a_seed_give_identical_geodesics_and_renders() -> None:
    (nav_a, ren_a), (nav_b, ren_b) = _world(4), _world(4)
    np.testing.assert_array_equal(nav_a.traversable, nav_b.traversable)
    pose = nav_a.sample_free_pose(np.random.default_rng(1))
    assert nav_b.sample_free_pose(np.random.default_rng(1)) == pose
    for conn in ("4", "any"):
        da = nav_a.distance_field(pose.xy[None], conn)
        db = nav_b.distance_field(pose.xy[None], conn)
        np.testing.assert_array_equal(da, db)
        assert np.isfinite(da).sum() == nav_a.traversable.sum()  # one connected house
    cam = WorldConfig().camera
    va, vb = ren_a.render(pose, cam), ren_b.render(pose, cam)
    assert va.rgb.tobytes() == vb.rgb.tobytes()
    np.testing.assert_array_equal(va.depth_m, vb.depth_m)
    np.testing.assert_array_equal(va.object_id, vb.object_id)


def test_another_seed_gives_another_house() -> None:
    (nav_a, _), (nav_b, _) = _world(4), _world(5)
    assert nav_a.grid.shape != nav_b.grid.shape or not np.array_equal(
        nav_a.traversable, nav_b.traversable
    )
