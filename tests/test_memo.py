"""Map updates kept by depth image and pose (``connav.mapping.memo``): a memoised obstacle map
and detector coverage equal the plain ones update for update, on the tiny room's real
renders; what may not be kept is not."""

from __future__ import annotations

import math

import numpy as np
import pytest

from connav.geometry import SE2
from connav.mapping.coverage import DetectorCoverage
from connav.mapping.memo import DepthMemo
from connav.mapping.occupancy import OccupancyMap

POSES = [
    SE2(1.05, 1.95, 0.0),
    SE2(1.05, 1.95, math.pi / 2),
    SE2(6.05, 1.45, math.pi / 2),
    SE2(6.05, 1.45, math.pi),
]


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def test_a_hit_needs_the_same_array_pose_and_kind() -> None:
    memo = DepthMemo(max_entries=2)
    calls: list[str] = []

    def make(tag: str) -> str:
        calls.append(tag)
        return tag

    a = _frozen(np.zeros((2, 2), dtype=np.float32))
    b = _frozen(np.zeros((2, 2), dtype=np.float32))  # equal pixels, another array
    p = SE2(1.0, 2.0, 0.5)
    assert memo.get("k", a, p, lambda: make("a")) == "a"
    assert memo.get("k", a, SE2(1.0, 2.0, 0.5), lambda: make("again")) == "a"  # equal pose
    assert memo.get("k", b, p, lambda: make("b")) == "b"  # another array: computed
    assert memo.get("k", a, SE2(1.0, 2.0, 0.5 + 1e-12), lambda: make("turned")) == "turned"
    assert calls == ["a", "b", "turned"] and (memo.hits, memo.misses) == (1, 3)
    assert len(memo) == 2  # the least recently used (a at p) dropped
    assert memo.get("other", b, p, lambda: make("kind")) == "kind"
    writable = np.zeros((2, 2), dtype=np.float32)
    memo.get("k", writable, p, lambda: make("w1"))
    memo.get("k", writable, p, lambda: make("w2"))
    assert calls[-2:] == ["w1", "w2"] and len(memo) == 2  # never kept
    memo.clear()
    assert len(memo) == 0
    with pytest.raises(ValueError, match="max_entries"):
        DepthMemo(0)


def test_memoised_maps_equal_the_plain_ones(tiny) -> None:  # type: ignore[no-untyped-def]
    """Two robots update from the same read-only renders (some poses twice, as episodes that
    retrace each other): with a shared memo their obstacle maps and coverage equal a robot's
    without one after every update, and the second robot computes nothing."""
    nav, cfg = tiny.nav, tiny.config
    depths = [_frozen(tiny.renderer.render(p, cfg.camera).depth_m) for p in POSES]
    order = [0, 1, 0, 2, 3, 2, 1]
    memo = DepthMemo()

    def robot(m: DepthMemo | None) -> tuple[OccupancyMap, DetectorCoverage]:
        return (
            OccupancyMap(nav.grid, cfg.camera, memo=m),
            DetectorCoverage(nav.grid, cfg.camera, cfg.detector, memo=m),
        )

    plain, first, second = robot(None), robot(memo), robot(memo)
    for k in order:
        news = []
        for occ, cov in (plain, first):
            occ.update(depths[k], POSES[k])
            news.append(cov.update(depths[k], POSES[k]))
        assert news[0] == news[1]
        np.testing.assert_array_equal(first[0].logodds, plain[0].logodds)
        np.testing.assert_array_equal(first[1].swept, plain[1].swept)
    misses = memo.misses
    assert misses == 2 * len(POSES) and memo.hits == 2 * (len(order) - len(POSES))
    for k in order:
        second[0].update(depths[k], POSES[k])
        second[1].update(depths[k], POSES[k])
    assert memo.misses == misses
    np.testing.assert_array_equal(second[0].logodds, plain[0].logodds)
    np.testing.assert_array_equal(second[1].swept, plain[1].swept)
    assert plain[0].free.sum() > 500 and plain[1].swept.sum() > 100  # real updates


def test_a_writable_depth_image_is_computed_every_time(tiny) -> None:  # type: ignore[no-untyped-def]
    """Its pixels may change under the same array: the memo never keeps it."""
    nav, cfg = tiny.nav, tiny.config
    depth = tiny.renderer.render(POSES[2], cfg.camera).depth_m.copy()
    memo = DepthMemo()
    occ = OccupancyMap(nav.grid, cfg.camera, memo=memo)
    occ.update(depth, POSES[2])
    depth[:] = 0.5  # a wall 0.5 m ahead now
    occ.update(depth, POSES[2])
    ref = OccupancyMap(nav.grid, cfg.camera)
    ref.update(tiny.renderer.render(POSES[2], cfg.camera).depth_m, POSES[2])
    ref.update(depth, POSES[2])
    np.testing.assert_array_equal(occ.logodds, ref.logodds)
    assert len(memo) == 0
