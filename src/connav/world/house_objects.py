"""The looks and shapes of a generated house's objects: the colours and surface patterns
(:func:`pattern_texture`), tri-planar texturing of a part (:func:`textured_part`), and the
shape families (:data:`SHAPES`: cabinet, table, chair, lamp, ...), each a builder of an
object's main and accent parts from a random generator."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh
from PIL import Image

COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 35),
    "orange": (240, 130, 20),
    "yellow": (240, 215, 40),
    "lime": (150, 210, 40),
    "green": (30, 140, 60),
    "teal": (20, 150, 150),
    "cyan": (60, 200, 230),
    "blue": (30, 70, 200),
    "navy": (20, 30, 90),
    "purple": (120, 50, 170),
    "magenta": (220, 40, 160),
    "pink": (250, 160, 190),
    "brown": (120, 70, 30),
    "white": (240, 240, 235),
    "grey": (128, 128, 128),
    "black": (25, 25, 25),
}
PATTERNS = ("solid", "hstripes", "vstripes", "checker", "dots", "diagonal", "grid", "rings")
_TEX_PX = 64


def pattern_texture(
    pattern: str, main: tuple[int, int, int], accent: tuple[int, int, int], size_px: int = _TEX_PX
) -> np.ndarray:
    """A tileable ``(size, size, 3)`` uint8 texture of ``pattern`` in two colours."""
    yy, xx = np.mgrid[0:size_px, 0:size_px] / size_px
    if pattern == "solid":
        m = np.zeros_like(xx, dtype=bool)
    elif pattern == "hstripes":
        m = (yy * 4) % 1.0 < 0.5
    elif pattern == "vstripes":
        m = (xx * 4) % 1.0 < 0.5
    elif pattern == "checker":
        m = ((np.floor(xx * 2) + np.floor(yy * 2)) % 2) == 1
    elif pattern == "dots":
        m = np.hypot((xx * 2) % 1.0 - 0.5, (yy * 2) % 1.0 - 0.5) < 0.28
    elif pattern == "diagonal":
        m = ((xx + yy) * 3) % 1.0 < 0.5
    elif pattern == "grid":
        m = ((xx * 2) % 1.0 < 0.2) | ((yy * 2) % 1.0 < 0.2)
    elif pattern == "rings":
        m = (np.hypot(xx - 0.5, yy - 0.5) * 5) % 1.0 < 0.5
    else:
        raise ValueError(f"unknown pattern {pattern!r}")
    out = np.empty((size_px, size_px, 3), dtype=np.uint8)
    out[:] = main
    out[m] = accent
    return out


def textured_part(
    mesh: trimesh.Trimesh, transform: np.ndarray, texture: np.ndarray, tile_m: float
) -> trimesh.Trimesh:
    """``mesh`` in its local frame, UV-mapped tri-planarly (tile ``tile_m`` [m]), moved by
    ``transform`` into the world. Vertices are unmerged so each face owns its UVs."""
    local = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]  # (F, 3, 3)
    normal = np.cross(local[:, 1] - local[:, 0], local[:, 2] - local[:, 0])
    axis = np.argmax(np.abs(normal), axis=1)  # dominant axis of each face
    # Project each face on the plane of the two other axes.
    first = np.where(axis == 0, 1, 0)
    second = np.where(axis == 2, 1, 2)
    flat = local.reshape(-1, 3)
    rows = np.arange(len(flat))
    uv = (
        np.stack([flat[rows, np.repeat(first, 3)], flat[rows, np.repeat(second, 3)]], axis=1)
        / tile_m
    )
    world = flat @ transform[:3, :3].T + transform[:3, 3]
    faces = np.arange(len(flat)).reshape(-1, 3)
    # A white base colour: the texture alone gives the colour (trimesh's default is grey).
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=Image.fromarray(texture), baseColorFactor=[255, 255, 255, 255]
    )
    visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return trimesh.Trimesh(world, faces, visual=visual, process=False)


def _box(
    extents: tuple[float, float, float], centre: tuple[float, float, float]
) -> trimesh.Trimesh:
    return trimesh.creation.box(
        extents=extents, transform=trimesh.transformations.translation_matrix(centre)
    )


def _cyl(radius: float, height: float, z0: float, sections: int = 24) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(
        radius=radius,
        height=height,
        sections=sections,
        transform=trimesh.transformations.translation_matrix((0, 0, z0 + height / 2)),
    )


def _sphere(radius: float, z: float) -> trimesh.Trimesh:
    s = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    s.apply_translation((0, 0, z))
    return s


def _cone(radius: float, height: float, z0: float) -> trimesh.Trimesh:
    c = trimesh.creation.cone(radius=radius, height=height, sections=24)
    c.apply_translation((0, 0, z0))
    return c


# A shape family builds ``(main parts, accent parts, footprint depth [m])`` in the object's
# frame (x forward = facing the room, z up, base at z = 0) from a random generator.
PartsBuilder = Callable[[np.random.Generator], tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]]


def _cabinet(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    w, d, h = r.uniform(0.45, 0.7), r.uniform(0.35, 0.5), r.uniform(0.6, 1.1)
    body = _box((d, w, h), (0, 0, h / 2))
    top = _box((d + 0.04, w + 0.04, 0.04), (0, 0, h + 0.02))
    return [body], [top]


def _table(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    w, d, h = r.uniform(0.5, 0.7), r.uniform(0.45, 0.6), r.uniform(0.45, 0.75)
    top = _box((d, w, 0.06), (0, 0, h - 0.03))
    legs = [
        _box((0.05, 0.05, h - 0.06), (sx * (d / 2 - 0.05), sy * (w / 2 - 0.05), (h - 0.06) / 2))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return [top], legs


def _chair(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    w, h = r.uniform(0.4, 0.55), r.uniform(0.4, 0.5)
    seat = _box((w, w, 0.08), (0, 0, h))
    back = _box((0.08, w, r.uniform(0.4, 0.6)), (-w / 2 + 0.04, 0, 0))
    back.apply_translation((0, 0, h + back.extents[2] / 2 + 0.04))
    legs = [
        _box((0.05, 0.05, h - 0.04), (sx * (w / 2 - 0.04), sy * (w / 2 - 0.04), (h - 0.04) / 2))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return [seat, back], legs


def _lamp(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    h = r.uniform(0.9, 1.3)
    base = _cyl(0.16, 0.05, 0.0)
    pole = _cyl(0.025, h - 0.3, 0.05, sections=8)
    shade = (
        _cyl(r.uniform(0.17, 0.24), 0.3, h - 0.3)
        if r.random() < 0.5
        else _cone(0.26, 0.32, h - 0.32)
    )
    return [shade], [base, pole]


def _vase(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    rad, h = r.uniform(0.12, 0.2), r.uniform(0.35, 0.6)
    body = _cyl(rad, h, 0.0)
    neck = _cyl(rad * 0.55, 0.12, h)
    return [body], [neck]


def _ball(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    rad = r.uniform(0.16, 0.26)
    stand = _cyl(rad * 0.8, 0.25, 0.0)
    return [_sphere(rad, 0.25 + rad * 0.95)], [stand]


def _barrel(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    rad, h = r.uniform(0.2, 0.3), r.uniform(0.5, 0.9)
    body = _cyl(rad, h, 0.0)
    rim = _cyl(rad + 0.02, 0.05, h)
    return [body], [rim]


def _cone_stand(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    rad, h = r.uniform(0.18, 0.27), r.uniform(0.45, 0.7)
    stand = _box((2 * rad + 0.05, 2 * rad + 0.05, 0.2), (0, 0, 0.1))
    return [_cone(rad, h, 0.2)], [stand]


def _stack(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    parts, z, s = [], 0.0, r.uniform(0.45, 0.6)
    for _ in range(3):
        h = r.uniform(0.18, 0.3)
        parts.append(_box((s, s, h), (0, 0, z + h / 2)))
        z += h
        s *= 0.75
    return parts[0::2], parts[1::2]


def _plant(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    rad, h = r.uniform(0.14, 0.2), r.uniform(0.25, 0.4)
    pot = _cyl(rad, h, 0.0)
    foliage = _sphere(r.uniform(0.25, 0.33), h + 0.25)
    return [pot], [foliage]


def _armchair(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    w, d = r.uniform(0.6, 0.75), r.uniform(0.55, 0.65)
    base = _box((d, w, 0.4), (0, 0, 0.2))
    back = _box((0.15, w, 0.45), (-d / 2 + 0.075, 0, 0.625))
    arms = [_box((d, 0.12, 0.22), (0, s * (w / 2 - 0.06), 0.51)) for s in (-1, 1)]
    return [base, back], arms


def _totem(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    rad, h = r.uniform(0.12, 0.18), r.uniform(0.6, 1.0)
    body = trimesh.creation.capsule(height=h - 2 * rad, radius=rad, count=[16, 16])
    body.apply_translation((0, 0, h / 2 + 0.05))
    foot = _box((0.3, 0.3, 0.05), (0, 0, 0.025))
    return [body], [foot]


def _drum(r: np.random.Generator) -> tuple[list[trimesh.Trimesh], list[trimesh.Trimesh]]:
    rad = r.uniform(0.2, 0.28)
    body = _cyl(rad, r.uniform(0.3, 0.45), 0.0, sections=6)  # a hexagonal prism
    top = _sphere(0.08, body.bounds[1][2] + 0.06)
    return [body], [top]


SHAPES: dict[str, PartsBuilder] = {
    "cabinet": _cabinet,
    "table": _table,
    "chair": _chair,
    "lamp": _lamp,
    "vase": _vase,
    "ball": _ball,
    "barrel": _barrel,
    "cone": _cone_stand,
    "stack": _stack,
    "plant": _plant,
    "armchair": _armchair,
    "totem": _totem,
    "drum": _drum,
}
