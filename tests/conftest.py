"""Shared fixtures: a tiny hand-built scene (every dimension known) and generated house 0.

The tiny scene, world z-up metres, is one 8 m × 4 m room:

* ``floor``: a textured slab, top at z = 0, over x ∈ [0, 8], y ∈ [0, 4];
* ``wall_s/n/w/e``: solid 0.1 m thick, 2.5 m tall face-coloured boxes along the edges;
* ``partition``: a zero-thickness vertical quad (two triangles, vertex colours) at
  x = 4.03, y ∈ [0.1, 2.5], z ∈ [0, 2.5], leaving a gap at y ∈ [2.5, 3.9];
* object 1 (``obj0001_top``): a floating table top, z ∈ [0.68, 0.72], not a target;
* object 2 (``obj0002_body``): a 0.2 m pillar, x ∈ [2.95, 3.15], y ∈ [0.95, 1.15],
  z ∈ [0, 0.9], a target.

Grid cells (0.1 m, the navgrid's margin puts the origin at -0.1) have centres at x.x5, so the
poses used in tests sit on cell centres and never on a cell boundary.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from PIL import Image

from connav.allocator import keep_freed_memory
from connav.config import RobotConfig, WorldConfig
from connav.world.navgrid import NavGrid
from connav.world.render import Renderer
from connav.world.scene import Room, Scene, SceneObject

# The connav command's allocator settings, whichever test runs first (the CNN's activations
# are otherwise faulted in page by page on every batch).
keep_freed_memory()

WALL_H = 2.5
PARTITION_X = 4.03
PARTITION_Y = (0.1, 2.5)
TABLE_LO, TABLE_HI = (6.5, 2.9, 0.68), (7.2, 3.5, 0.72)
PILLAR_LO, PILLAR_HI = (2.95, 0.95, 0.0), (3.15, 1.15, 0.9)
CHECKER = np.array(
    [[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], dtype=np.uint8
)  # texture rows top to bottom


def box_mesh(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> trimesh.Trimesh:
    """An axis-aligned closed box from its corners (outward normals)."""
    lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    tf = trimesh.transformations.translation_matrix((lo_a + hi_a) / 2)
    return trimesh.creation.box(extents=hi_a - lo_a, transform=tf)


def coloured_box(
    lo: tuple[float, float, float], hi: tuple[float, float, float], rgb: tuple[int, int, int]
) -> trimesh.Trimesh:
    m = box_mesh(lo, hi)
    fc = np.tile(np.array([*rgb, 255], dtype=np.uint8), (len(m.faces), 1))
    m.visual = trimesh.visual.ColorVisuals(m, face_colors=fc)
    return m


def tiny_scene() -> Scene:
    floor = box_mesh((0.0, 0.0, -0.02), (8.0, 4.0, 0.0))
    uv = floor.vertices[:, :2] / 2.0  # the checker repeats every 2 m on the top face
    floor.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(CHECKER))
    t = 0.1
    meshes: dict[str, trimesh.Trimesh] = {
        "floor": floor,
        "wall_s": coloured_box((0, 0, 0), (8, t, WALL_H), (200, 180, 160)),
        "wall_n": coloured_box((0, 4 - t, 0), (8, 4, WALL_H), (160, 180, 200)),
        "wall_w": coloured_box((0, t, 0), (t, 4 - t, WALL_H), (180, 200, 160)),
        "wall_e": coloured_box((8 - t, t, 0), (8, 4 - t, WALL_H), (200, 160, 180)),
    }
    x, (y0, y1) = PARTITION_X, PARTITION_Y
    partition = trimesh.Trimesh(
        vertices=[[x, y0, 0.0], [x, y1, 0.0], [x, y1, WALL_H], [x, y0, WALL_H]],
        faces=[[0, 1, 2], [0, 2, 3]],
        vertex_colors=[[255, 0, 0, 255], [0, 0, 255, 255], [0, 0, 255, 255], [255, 0, 0, 255]],
        process=False,
    )
    meshes["partition"] = partition
    meshes["obj0001_top"] = coloured_box(TABLE_LO, TABLE_HI, (120, 80, 40))
    meshes["obj0002_body"] = coloured_box(PILLAR_LO, PILLAR_HI, (220, 30, 30))
    objects = [
        SceneObject(
            id=1,
            name="table",
            category="table",
            x_m=6.85,
            y_m=3.2,
            z_m=0.68,
            yaw_rad=0.0,
            bbox_min=TABLE_LO,
            bbox_max=TABLE_HI,
            is_target=False,
        ),
        SceneObject(
            id=2,
            name="red pillar",
            category="pillar",
            x_m=3.05,
            y_m=1.05,
            z_m=0.0,
            yaw_rad=1.5,
            bbox_min=PILLAR_LO,
            bbox_max=PILLAR_HI,
            is_target=True,
            looks={"colour": "red", "against_wall": False},
        ),
    ]
    rooms = [Room("west", 0.0, 0.0, PARTITION_X, 4.0), Room("east", PARTITION_X, 0.0, 8.0, 4.0)]
    metadata = {"name": "tiny", "seed": 7, "nested": {"a": [1, 2.5], "b": None}}
    return Scene(meshes=meshes, objects=objects, rooms=rooms, metadata=metadata)


@dataclass(frozen=True)
class World:
    scene: Scene
    renderer: Renderer
    nav: NavGrid
    config: WorldConfig


@pytest.fixture(scope="session")
def tiny() -> World:
    """The tiny scene with its renderer and navgrid. Treat as read-only."""
    scene = tiny_scene()
    cfg = WorldConfig()
    return World(scene, Renderer(scene), NavGrid.from_scene(scene, cfg.robot, 0.1), cfg)


@pytest.fixture(scope="session")
def house() -> World:
    """``generate_house(0)`` with its renderer and navgrid. Treat as read-only."""
    from connav.world.houses import generate_house

    cfg = WorldConfig()
    scene = generate_house(0, cfg)
    return World(
        scene,
        Renderer(scene),
        NavGrid.from_scene(scene, RobotConfig(), cfg.map.resolution_m),
        cfg,
    )


@pytest.fixture(scope="session")
def house_dir(house: World, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """House 0 saved as a scene folder (``house0`` in a folder of its own). Treat as
    read-only; a test may write beside it (in its parent) under a name of its own."""
    out = tmp_path_factory.mktemp("house") / "house0"
    house.scene.save(out)
    return out


def read_pgm(path: Path) -> np.ndarray:
    """A binary PGM (P5, maxval 255) as ``(rows, cols)`` uint8, row 0 the file's first."""
    data = path.read_bytes()
    magic, size, maxval, pixels = data.split(b"\n", 3)
    assert magic == b"P5" and maxval == b"255"
    w, h = (int(v) for v in size.split())
    assert len(pixels) == w * h
    return np.frombuffer(pixels, dtype=np.uint8).reshape(h, w)


def tiny_proxy(world: World) -> Any:
    """A proxy over 8 views of 64 px along a line of ``world``, with a synthetic localiser at
    P^E 0 whose answer is fixed (the first view's pose): the same request always gets the
    same reply."""
    from connav.config import CameraConfig
    from connav.data.history import record_history
    from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
    from connav.perception.cellhead import CellMatcher
    from connav.transfer.localizers import PlaceClasses, SyntheticLocalizer
    from connav.transfer.proxy import StudentProxy

    poses = np.array([[1.0 + 0.5 * i, 2.0, 0.3 * i] for i in range(8)])
    history = record_history(world.renderer, poses, CameraConfig(width_px=64, height_px=64))
    matcher = CellMatcher(make_backbone(DEFAULT_BACKBONE))
    truth = history.pose(0)
    loc = SyntheticLocalizer(
        PlaceClasses(history.poses), 0.0, lambda _img: truth, np.random.default_rng(0)
    )
    return StudentProxy(history, matcher, loc)
