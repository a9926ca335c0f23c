"""The detector-aware student on small hand-made layouts: one regression test per failure
class of the paper's student (cannot get there, shuttling, passing by), the last one on an
imported y-up GLB with an objects JSON, as a user would bring a house."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from tests.conftest import PARTITION_X, PARTITION_Y, coloured_box

from connav.agent import AgentConfig
from connav.eval.episode import EpisodeRunner
from connav.geometry import SE2
from connav.world.scene import Scene, export_glb

pytestmark = pytest.mark.slow

WALL_H = 2.2
T = 0.1  # wall thickness [m]


def test_goes_round_the_partition_to_a_target_behind_it(tiny) -> None:  # type: ignore[no-untyped-def]
    """Cannot get there: the pillar (x 2.95-3.15, y 0.95-1.15) stands behind the partition
    (x = 4.03, y 0.1-2.5) from a start at (6.05, 1.05) facing east; the only way is the
    1.4 m gap at y 2.5-3.9, which the robot's own 0.25 m moves must get through."""
    runner = EpisodeRunner(tiny.scene, tiny.config)
    target = tiny.scene.targets[0].id
    start = SE2(6.05, 1.05, 0.0)
    res = runner.run(target, "start", "wo_merge", 0, AgentConfig(), student_start=start)
    assert res.trace.success and res.trace.end_reason == "detected"
    xy = np.asarray(res.trace.positions_world)
    crossed = xy[np.abs(xy[:, 0] - PARTITION_X) < 0.3]
    assert len(crossed) and crossed[:, 1].min() > PARTITION_Y[1]  # through the gap, not a wall
    assert res.trace.steps < 200


def test_a_view_that_sweeps_nothing_is_not_chosen_again_and_again(tiny, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Shuttling: with a detector whose coverage never grows (as when the planner's cone
    claims cells the real one cannot reach), the same viewpoint would be chosen forever.
    The student gives its claims up instead and the episode ends before the budget."""
    from connav.mapping.coverage import DetectorCoverage

    monkeypatch.setattr(DetectorCoverage, "update", lambda self, depth, pose: 0)
    runner = EpisodeRunner(tiny.scene, tiny.config)
    target = tiny.scene.targets[0].id
    start = SE2(6.05, 1.05, 0.0)
    res = runner.run(target, "start", "wo_merge", 0, AgentConfig(), student_start=start)
    tr = res.trace
    assert tr.steps < 500 and tr.end_reason in ("detected", "explored")
    assert tr.exclusions and set(tr.exclusions) <= {"unswept", "repeated", "unreachable"}
    # Without the guard one viewpoint would take every plan; here a node serves at most
    # its eight headings.
    goals = [tuple(np.round(g, 2)) for g in tr.subgoals_own]
    assert max(goals.count(g) for g in set(goals)) <= 8


def _l_house(tmp: Path) -> tuple[Scene, int]:
    """An L-shaped corridor with two small side rooms, exported as a y-up GLB and imported
    back with an objects JSON (y-up axes, metres). The target, a 0.3 m box, stands in the
    far corner of the first side room, whose door opens off the corridor's first leg."""
    # Floor only inside (the navigation grid keeps the largest free region).
    floors = {
        "floor_leg1": ((0, 0, -0.02), (7.5, 1.5, 0.0)),
        "floor_leg2": ((6.0, 1.5, -0.02), (7.5, 9, 0.0)),
        "floor_room1": ((2.5, 1.5, -0.02), (6.0, 4.0, 0.0)),
    }
    walls = {
        # corridor leg 1: y 0..1.5 from x 0 to 7.5; leg 2: x 6..7.5 from y 1.5 to 9
        "w_s": ((0, 0, 0), (7.5, T, WALL_H)),
        "w_w": ((0, 0, 0), (T, 1.5, WALL_H)),
        "w_n1": ((0, 1.5, 0), (2.5, 1.5 + T, WALL_H)),  # side room 1: x 2.5..5, y 1.5..4
        "w_n2": ((3.5, 1.5, 0), (6.0, 1.5 + T, WALL_H)),  # its door: x 2.5..3.5
        "w_e": ((7.5 - T, 0, 0), (7.5, 9, WALL_H)),
        "w_r1w": ((2.5 - T, 1.5, 0), (2.5, 4.0, WALL_H)),
        "w_r1n": ((2.5, 4.0 - T, 0), (6.0, 4.0, WALL_H)),
        "w_l2w": ((6.0, 1.5, 0), (6.0 + T, 9, WALL_H)),  # leg 2's west wall, closed
        "w_n": ((6.0, 9 - T, 0), (7.5, 9, WALL_H)),
    }
    meshes: dict[str, trimesh.Trimesh] = {
        name: coloured_box(lo, hi, (150, 150, 140)) for name, (lo, hi) in floors.items()
    }
    for name, (lo, hi) in walls.items():
        meshes[name] = coloured_box(lo, hi, (200, 190, 170))
    t_lo, t_hi = (5.55, 3.45, 0.0), (5.85, 3.75, 0.3)
    meshes["obj0007_box"] = coloured_box(t_lo, t_hi, (30, 60, 220))
    (tmp / "house.glb").write_bytes(export_glb(meshes))

    def y_up(lo: tuple[float, ...], hi: tuple[float, ...]) -> tuple[list[float], list[float]]:
        return [lo[0], lo[2], -hi[1]], [hi[0], hi[2], -lo[1]]

    b_lo, b_hi = y_up(t_lo, t_hi)
    spec = {
        "up_axis": "y",
        "unit_m": 1.0,
        "objects": [
            {"id": 7, "name": "blue box", "category": "box", "bbox_min": b_lo, "bbox_max": b_hi}
        ],
    }
    (tmp / "objects.json").write_text(json.dumps(spec))
    return Scene.import_mesh(tmp / "house.glb", tmp / "objects.json"), 7


def test_finds_a_small_target_beside_its_path_in_an_imported_house(tmp_path: Path) -> None:
    """Passing by: driving along the corridor the camera looks along the path, and the side
    room's far corner is never within 1.6 m and 20° of it; the search must turn into the
    room and look."""
    scene, target = _l_house(tmp_path)
    runner = EpisodeRunner(scene)
    start = SE2(0.55, 0.75, 0.0)
    # The paper's student drives past 0.7 m from it, calls the room visited, and gives up.
    paper = runner.run(target, "start", "wo_merge", 0, AgentConfig(student="paper"), start)
    assert not paper.trace.success and paper.trace.end_reason == "explored"
    res = runner.run(target, "start", "wo_merge", 0, AgentConfig(), student_start=start)
    assert res.trace.success, (res.trace.end_reason, res.record()["nearest_target_m"])
    # The frontier baseline of this student searches the same candidates, at random.
    res = runner.run(target, "start", "frontier", 0, AgentConfig(), student_start=start)
    assert res.trace.success, (res.trace.end_reason, res.record()["nearest_target_m"])
