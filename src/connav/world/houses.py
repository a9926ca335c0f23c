"""Procedural multi-room houses with 100+ distinguishable target objects.

Layout: a row of rooms, a corridor, and a second row of rooms (``n_cols`` rooms per row,
default 4, so 8 rooms and a corridor, ~18–24 m by ~11–14 m). Every room opens onto the
corridor through a door; neighbouring rooms share a door with probability 1/2. Each room
has its own wall colour and floor pattern, and every object its own look: a shape family
(cabinet, lamp, chair, ...) × a main colour × a surface pattern (stripes, checks, dots, ...)
with an accent colour, drawn without replacement so no two targets look alike.

Objects stand along the walls facing into the room, 1.2 m apart, and on a 1.6 m grid in
room interiors. A target is kept only if some traversable cell 0.6–1.5 m from it sees it at
camera height; the others stay in the house as non-target clutter. The same seed gives the
same house, byte for byte.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh

from connav.config import HouseConfig, WorldConfig
from connav.errors import ConnavError
from connav.world.house_objects import (
    COLOURS,
    PATTERNS,
    SHAPES,
    _box,
    pattern_texture,
    textured_part,
)
from connav.world.scene import Room, Scene, SceneObject

# The objects' looks and shapes live in connav.world.house_objects; named here too.
__all__ = [
    "COLOURS",
    "GENERATOR_VERSION",
    "PATTERNS",
    "ROOM_NAMES",
    "SHAPES",
    "WALL_COLOURS",
    "generate_house",
    "pattern_texture",
    "textured_part",
]

GENERATOR_VERSION = 1

ROOM_NAMES = (
    "living room",
    "kitchen",
    "bedroom",
    "bathroom",
    "study",
    "dining room",
    "nursery",
    "office",
    "laundry",
    "guest room",
    "playroom",
    "library",
)
WALL_COLOURS = (
    (222, 206, 180),
    (190, 210, 225),
    (214, 196, 214),
    (200, 222, 196),
    (232, 222, 170),
    (225, 190, 180),
    (180, 200, 200),
    (215, 215, 215),
    (236, 210, 190),
    (200, 190, 230),
)
_WALL_T_M = 0.1  # each room's own wall slab; shared walls are two slabs
_DOOR_HEIGHT_M = 2.05


@dataclass(frozen=True)
class _Slot:
    x_m: float
    y_m: float
    yaw_rad: float  # the direction the object faces
    against_wall: bool
    room: str


@dataclass(frozen=True)
class _Door:
    """An opening on the shared edge ``axis = coord`` spanning ``[lo, hi]``."""

    axis: str  # "x" for an edge of constant x, "y" for constant y
    coord: float
    lo: float
    hi: float


def _solid(rgb: tuple[int, int, int]) -> np.ndarray:
    return np.broadcast_to(np.asarray(rgb, dtype=np.uint8), (4, 4, 3)).copy()


def _room_meshes(
    room: Room,
    doors: list[_Door],
    wall_rgb: tuple[int, int, int],
    floor_tex: np.ndarray,
    cfg: HouseConfig,
) -> dict[str, trimesh.Trimesh]:
    """Floor slab and the four inner wall slabs of one room, cut for its doors.

    The floor stops at the walls' inner faces (door thresholds fill the openings), so no floor
    face lies under a wall's bottom face: the navigation grid's downward rays would otherwise
    tie between the two.
    """
    key = room.name.replace(" ", "_")
    out: dict[str, trimesh.Trimesh] = {}
    hgt, t = cfg.wall_height_m, _WALL_T_M
    w, d = room.x_max - room.x_min - 2 * t, room.y_max - room.y_min - 2 * t
    floor = _box((w, d, 0.02), (room.x_min + t + w / 2, room.y_min + t + d / 2, -0.01))
    out[f"floor_{key}"] = textured_part(floor, np.eye(4), floor_tex, 0.6)
    wall_tex = _solid(wall_rgb)
    sides = [
        ("s", "y", room.y_min, room.x_min, room.x_max, +1),
        ("n", "y", room.y_max, room.x_min, room.x_max, -1),
        ("w", "x", room.x_min, room.y_min, room.y_max, +1),
        ("e", "x", room.x_max, room.y_min, room.y_max, -1),
    ]
    for tag, axis, coord, lo, hi, inward in sides:
        openings = sorted(
            (dr.lo, dr.hi)
            for dr in doors
            if dr.axis == axis
            and abs(dr.coord - coord) < 1e-6
            and dr.lo >= lo - 1e-6
            and dr.hi <= hi + 1e-6  # only this room's doors, not others on the same line
        )
        cuts, start = [], lo
        for a, b in openings:
            if a > start:
                cuts.append((start, a, 0.0, hgt))
            cuts.append((a, b, _DOOR_HEIGHT_M, hgt))  # lintel over the door
            start = b
        if hi > start:
            cuts.append((start, hi, 0.0, hgt))
        for i, (a, b, z0, z1) in enumerate(cuts):
            mid_n = coord + inward * t / 2
            length, height = b - a, z1 - z0
            if axis == "y":
                box = _box((length, t, height), ((a + b) / 2, mid_n, (z0 + z1) / 2))
            else:
                box = _box((t, length, height), (mid_n, (a + b) / 2, (z0 + z1) / 2))
            out[f"wall_{key}_{tag}{i}"] = textured_part(box, np.eye(4), wall_tex, 1.0)
        for i, (a, b) in enumerate(openings):  # this room's half of the door's threshold
            mid_n = coord + inward * t / 2
            if axis == "y":
                sill = _box((b - a, t, 0.02), ((a + b) / 2, mid_n, -0.01))
            else:
                sill = _box((t, b - a, 0.02), (mid_n, (a + b) / 2, -0.01))
            out[f"floor_{key}_door_{tag}{i}"] = textured_part(sill, np.eye(4), floor_tex, 0.6)
    return out


def _wall_slots(
    room: Room, doors: list[_Door], cfg: HouseConfig, margin_m: float = 0.8
) -> list[_Slot]:
    slots: list[_Slot] = []
    t = _WALL_T_M
    # (axis of the edge, the edge's coordinate, the wall's inner face, span, facing yaw)
    sides = [
        ("y", room.y_min, room.y_min + t, room.x_min, room.x_max, math.pi / 2),
        ("y", room.y_max, room.y_max - t, room.x_min, room.x_max, -math.pi / 2),
        ("x", room.x_min, room.x_min + t, room.y_min, room.y_max, 0.0),
        ("x", room.x_max, room.x_max - t, room.y_min, room.y_max, math.pi),
    ]
    for axis, edge, face, lo, hi, yaw in sides:
        blocked = [
            (dr.lo - 0.7, dr.hi + 0.7)
            for dr in doors
            if dr.axis == axis and abs(dr.coord - edge) < 1e-6
        ]
        n = int(math.floor((hi - lo - 2 * margin_m) / cfg.wall_slot_spacing_m)) + 1
        if n <= 0:
            continue
        span = (n - 1) * cfg.wall_slot_spacing_m
        start = lo + (hi - lo - span) / 2
        for k in range(n):
            s = start + k * cfg.wall_slot_spacing_m
            if any(a <= s <= b for a, b in blocked):
                continue
            if axis == "y":
                slots.append(_Slot(s, face, yaw, True, room.name))
            else:
                slots.append(_Slot(face, s, yaw, True, room.name))
    return slots


def _island_slots(room: Room, rng: np.random.Generator, spacing_m: float = 1.6) -> list[_Slot]:
    inset = 1.7
    x0, x1 = room.x_min + inset, room.x_max - inset
    y0, y1 = room.y_min + inset, room.y_max - inset
    if x1 < x0 or y1 < y0:
        return []
    nx = int(math.floor((x1 - x0) / spacing_m)) + 1
    ny = int(math.floor((y1 - y0) / spacing_m)) + 1
    xs = x0 + (x1 - x0 - (nx - 1) * spacing_m) / 2 + spacing_m * np.arange(nx)
    ys = y0 + (y1 - y0 - (ny - 1) * spacing_m) / 2 + spacing_m * np.arange(ny)
    return [
        _Slot(float(x), float(y), float(rng.uniform(-math.pi, math.pi)), False, room.name)
        for x in xs
        for y in ys
    ]


def _layout(rng: np.random.Generator, cfg: HouseConfig) -> tuple[list[Room], list[_Door]]:
    n_cols = int(rng.choice(cfg.n_cols_choices))
    widths = np.round(rng.uniform(*cfg.room_width_m, size=n_cols), 1)
    d_lo, d_hi = np.round(rng.uniform(*cfg.room_depth_m, size=2), 1)
    corridor = round(float(rng.uniform(*cfg.corridor_width_m)), 1)
    xs = np.concatenate([[0.0], np.cumsum(widths)])
    y_c0, y_c1 = float(d_lo), float(d_lo + corridor)
    y_top = float(y_c1 + d_hi)
    names = list(rng.permutation(ROOM_NAMES))[: 2 * n_cols]
    rooms: list[Room] = []
    doors: list[_Door] = []
    dw = cfg.door_width_m
    for row, (ya, yb, edge) in enumerate([(0.0, y_c0, y_c0), (y_c1, y_top, y_c1)]):
        for c in range(n_cols):
            x0, x1 = float(xs[c]), float(xs[c + 1])
            rooms.append(Room(str(names[row * n_cols + c]), x0, ya, x1, yb))
            centre = float(np.round(rng.uniform(x0 + 0.9 + dw / 2, x1 - 0.9 - dw / 2), 1))
            doors.append(_Door("y", edge, centre - dw / 2, centre + dw / 2))
            if c > 0 and rng.random() < 0.5:
                yc = float(np.round(rng.uniform(ya + 0.9 + dw / 2, yb - 0.9 - dw / 2), 1))
                doors.append(_Door("x", x0, yc - dw / 2, yc + dw / 2))
    rooms.append(Room("corridor", 0.0, y_c0, float(xs[-1]), y_c1))
    return rooms, doors


def _looks(rng: np.random.Generator, n: int) -> list[tuple[str, str, str, str]]:
    """``n`` distinct (shape, main colour, pattern, accent colour) looks."""
    combos = [(s, c, p) for s in SHAPES for c in COLOURS for p in PATTERNS]
    order = rng.permutation(len(combos))
    names = list(COLOURS)
    out = []
    for i in order[:n]:
        s, c, p = combos[i]
        accent = names[(names.index(c) + int(rng.integers(3, len(names) - 2))) % len(names)]
        out.append((s, c, p, accent))
    return out


def _place_object(
    oid: int, slot: _Slot, look: tuple[str, str, str, str], rng: np.random.Generator
) -> tuple[SceneObject, dict[str, trimesh.Trimesh]]:
    shape, colour, pattern, accent = look
    main_parts, accent_parts = SHAPES[shape](rng)
    local = np.concatenate([p.vertices for p in main_parts + accent_parts])
    lo, hi = local.min(axis=0), local.max(axis=0)
    # Against a wall the object's back stands 5 cm off it; an island is centred on its slot.
    back_off = 0.05 - lo[0] if slot.against_wall else -(lo[0] + hi[0]) / 2
    c, s = math.cos(slot.yaw_rad), math.sin(slot.yaw_rad)
    x = slot.x_m + c * back_off
    y = slot.y_m + s * back_off
    # 1 mm above the floor: a bottom face flush with the floor's top would tie for the
    # navigation grid's downward rays.
    tf = trimesh.transformations.compose_matrix(
        angles=(0, 0, slot.yaw_rad), translate=(x, y, 0.001)
    )
    tile = float(rng.uniform(0.12, 0.2))
    main_tex = pattern_texture(pattern, COLOURS[colour], COLOURS[accent])
    accent_tex = _solid(COLOURS[accent])
    meshes: dict[str, trimesh.Trimesh] = {}
    for i, part in enumerate(main_parts):
        meshes[f"obj{oid:04d}_m{i}"] = textured_part(part, tf, main_tex, tile)
    for i, part in enumerate(accent_parts):
        meshes[f"obj{oid:04d}_a{i}"] = textured_part(part, tf, accent_tex, tile)
    world = np.concatenate([m.vertices for m in meshes.values()])
    blo, bhi = world.min(axis=0), world.max(axis=0)
    word = {
        "solid": "plain",
        "hstripes": "striped",
        "vstripes": "pinstriped",
        "checker": "checked",
        "dots": "dotted",
        "diagonal": "diagonal-striped",
        "grid": "gridded",
        "rings": "ringed",
    }
    obj = SceneObject(
        id=oid,
        name=f"{colour} {word[pattern]} {shape}",
        category=shape,
        x_m=float(x),
        y_m=float(y),
        z_m=0.0,
        yaw_rad=float(slot.yaw_rad),
        bbox_min=(float(blo[0]), float(blo[1]), float(blo[2])),
        bbox_max=(float(bhi[0]), float(bhi[1]), float(bhi[2])),
        is_target=True,
        looks={
            "shape": shape,
            "colour": colour,
            "pattern": pattern,
            "accent": accent,
            "room": slot.room,
            "against_wall": slot.against_wall,
        },
    )
    return obj, meshes


def generate_house(seed: int, config: WorldConfig | None = None) -> Scene:
    """The house of ``seed``: rooms, doors, furniture and at least ``min_targets`` targets."""
    from connav.world.navgrid import NavGrid
    from connav.world.render import Renderer

    cfg = config or WorldConfig()
    hc = cfg.house
    if seed < 0:
        raise ConnavError(f"seed must be >= 0, got {seed}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), GENERATOR_VERSION]))
    for _attempt in range(5):
        rooms, doors = _layout(rng, hc)
        meshes: dict[str, trimesh.Trimesh] = {}
        palette = rng.permutation(len(WALL_COLOURS))
        floor_patterns = ("checker", "hstripes", "grid", "solid", "vstripes", "diagonal")
        for i, room in enumerate(rooms):
            wall = WALL_COLOURS[int(palette[i % len(palette)])]
            base = tuple(int(v) for v in rng.integers(90, 200, size=3))
            other = tuple(int(min(255, v + 35)) for v in base)
            ftex = pattern_texture(floor_patterns[i % len(floor_patterns)], base, other)  # type: ignore[arg-type]
            meshes.update(_room_meshes(room, doors, wall, ftex, hc))
        x_max = max(r.x_max for r in rooms)
        y_max = max(r.y_max for r in rooms)
        ceiling = _box((x_max, y_max, 0.02), (x_max / 2, y_max / 2, hc.wall_height_m + 0.01))
        meshes["ceiling"] = textured_part(ceiling, np.eye(4), _solid((235, 235, 230)), 1.0)

        slots: list[_Slot] = []
        for room in rooms:
            if room.name == "corridor":
                continue
            slots.extend(_wall_slots(room, doors, hc))
            slots.extend(_island_slots(room, rng))
        corridor = rooms[-1]
        slots.extend(s for s in _wall_slots(corridor, doors, hc) if s.yaw_rad == -math.pi / 2)
        looks = _looks(rng, len(slots))
        objects: list[SceneObject] = []
        for oid, (slot, look) in enumerate(zip(slots, looks)):
            obj, parts = _place_object(oid, slot, look, rng)
            objects.append(obj)
            meshes.update(parts)
        scene = Scene(
            meshes=meshes,
            objects=objects,
            rooms=rooms,
            metadata={
                "generator": "connav.world.houses",
                "generator_version": GENERATOR_VERSION,
                "seed": int(seed),
                "wall_height_m": hc.wall_height_m,
            },
        )
        nav = NavGrid.from_scene(scene, cfg.robot, cfg.map.resolution_m)
        visible = nav.visible_objects(Renderer(scene), objects, cfg.camera.height_m)
        scene.objects = [o if visible[i] else _non_target(o) for i, o in enumerate(scene.objects)]
        if len(scene.targets) >= hc.min_targets:
            return scene
    raise ConnavError(f"seed {seed}: could not place {hc.min_targets} visible targets in 5 layouts")


def _non_target(o: SceneObject) -> SceneObject:
    return SceneObject(
        o.id,
        o.name,
        o.category,
        o.x_m,
        o.y_m,
        o.z_m,
        o.yaw_rad,
        o.bbox_min,
        o.bbox_max,
        is_target=False,
        looks=o.looks,
    )
