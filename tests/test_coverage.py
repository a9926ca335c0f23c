"""Detector coverage (``connav.mapping.coverage``): what the ideal detector's cone has swept.

Analytic depth first (the object-map tests' camera: 32 × 8 px, 60° hfov, unpitched, 0.75 m
up): a wall perpendicular to the optical axis at distance d gives z-depth d in every pixel, so
the swept range along bearing b is d / cos b, capped at the detector's 1.6 m. Then the real
renderer on the tiny scene, whose walls and pillar are known to the centimetre.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from connav.config import CameraConfig, DetectorConfig, WorldConfig
from connav.geometry import SE2, GridSpec
from connav.mapping.coverage import DetectorCoverage

CAM = CameraConfig(width_px=32, height_px=8, hfov_deg=60.0, height_m=0.75, pitch_deg=0.0)
DET = DetectorConfig()
GRID = GridSpec(-5.0, -5.0, 0.1, 100, 100)


def coverage(camera: CameraConfig = CAM) -> DetectorCoverage:
    return DetectorCoverage(GRID, camera, DET)


def test_wall_ranges_are_distance_over_cosine() -> None:
    cov = coverage()
    rng, seen = cov.ranges(np.full((CAM.height_px, CAM.width_px), 1.2, dtype=np.float32))
    assert seen.all()
    # The 2° bins span the detector's ±20°; each bin's nearest return is its pixel column
    # nearest the axis, so the range is at least 1.2 and at most 1.2 / cos(edge of the bin).
    assert len(cov.bin_bearings_rad) == 20
    edge = np.abs(cov.bin_bearings_rad) + math.radians(1.0)
    assert np.all(rng >= 1.2 - 1e-9) and np.all(rng <= 1.2 / np.cos(edge) + 1e-9)
    far, _ = cov.ranges(np.full((CAM.height_px, CAM.width_px), 3.0, dtype=np.float32))
    assert np.all(far == DET.range_m)  # beyond range: the whole 1.6 m is swept


def test_no_return_and_unmeasured_pixels() -> None:
    cov = coverage()
    depth = np.zeros((CAM.height_px, CAM.width_px), dtype=np.float32)  # nothing in range
    rng, seen = cov.ranges(depth)
    assert seen.all() and np.all(rng == DET.range_m)
    rng, seen = cov.ranges(np.full_like(depth, np.nan))  # nothing measured: nothing swept
    assert not seen.any()
    assert cov.update(np.full_like(depth, np.nan), SE2(0.0, 0.0, 0.0)) == 0
    assert not cov.swept.any()


def test_floor_returns_do_not_stop_the_sweep() -> None:
    # Pitched 30° down from 0.75 m: the centre row meets the floor at 0.75 / tan 30° = 1.30 m.
    cam = CameraConfig(width_px=32, height_px=8, hfov_deg=60.0, height_m=0.75, pitch_deg=-30.0)
    cov = coverage(cam)
    depth = np.full((cam.height_px, cam.width_px), 1.5, dtype=np.float32)  # z-depth 1.5 m
    # A point at z-depth 1.5 on the pitched axis of row r lies below the floor for the lower
    # rows: those are floor returns (z <= 0.05) and only the upper rows are surfaces.
    rng, seen = cov.ranges(depth)
    assert seen.all()
    assert np.all(rng > 1.2) and np.all(rng <= DET.range_m)


def test_update_sweeps_the_cone_up_to_the_wall() -> None:
    cov = coverage()
    pose = SE2(0.05, 0.05, 0.0)  # a cell centre, looking along +x
    new = cov.update(np.full((CAM.height_px, CAM.width_px), 1.0, dtype=np.float32), pose)
    swept = cov.swept
    assert new == int(swept.sum()) > 0
    gx, gy = GRID.cell_centres()
    dx, dy = gx[swept] - pose.x_m, gy[swept] - pose.y_m
    # Every swept cell is in front of the wall (x = 1.05, plus the wall's own cell) and in the
    # cone (±20°, widened by a cell's half diagonal).
    assert np.all(dx <= 1.0 + 0.1)
    bearing = np.degrees(np.abs(np.arctan2(dy, np.maximum(dx, 1e-9))))
    near = np.hypot(dx, dy) > 0.3
    assert np.all(bearing[near] <= 20.0 + math.degrees(math.atan(0.071 / 0.3)))
    # The axis cells from the robot to the wall are all swept; the cell behind is not.
    row = GRID.world_to_cell(np.array([[0.05, 0.05]]))[0, 0]
    cols = GRID.world_to_cell(np.array([[x, 0.05] for x in np.arange(0.05, 1.06, 0.1)]))[:, 1]
    assert swept[row, cols].all()
    behind = GRID.world_to_cell(np.array([[1.25, 0.05]]))[0]
    assert not swept[behind[0], behind[1]]
    assert cov.update(np.full((CAM.height_px, CAM.width_px), 1.0, dtype=np.float32), pose) == 0


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-2.0, 2.0),
    y=st.floats(-2.0, 2.0),
    yaw=st.floats(-math.pi, math.pi),
    d=st.floats(0.2, 4.0),
)
def test_swept_cells_lie_within_range_and_cone(x: float, y: float, yaw: float, d: float) -> None:
    cov = coverage()
    cov.update(np.full((CAM.height_px, CAM.width_px), d, dtype=np.float32), SE2(x, y, yaw))
    gx, gy = GRID.cell_centres()
    dist = np.hypot(gx[cov.swept] - x, gy[cov.swept] - y)
    # Up to min(range, the wall's slant distance) + half a cell, plus the cell's half diagonal.
    reach = min(DET.range_m, d / math.cos(math.radians(21.0))) + 0.05 + 0.0708
    assert dist.max() <= reach


@pytest.mark.parametrize("yaw", [0.0, math.pi])
def test_rendered_tiny_room(tiny, yaw: float) -> None:  # type: ignore[no-untyped-def]
    """From (6.45, 2.05): looking east the wall's inner face (x = 7.9) is 1.45 m away, so the
    sweep stops there; looking west the nearest surface (the partition, x = 4.03) is 2.42 m
    away, so the whole 1.6 m is swept."""
    from connav.world.render import Renderer

    cfg: WorldConfig = tiny.config
    renderer: Renderer = tiny.renderer
    pose = SE2(6.45, 2.05, yaw)
    depth = renderer.render(pose, cfg.camera).depth_m
    cov = DetectorCoverage(GridSpec(0.0, 0.0, 0.1, 40, 80), cfg.camera, cfg.detector)
    rng, seen = cov.ranges(depth)
    assert seen.all()
    if yaw == 0.0:
        want = 1.45 / np.cos(cov.bin_bearings_rad)
        assert np.allclose(rng, np.minimum(want, 1.6), atol=0.03)
    else:
        assert np.all(rng == pytest.approx(1.6))
