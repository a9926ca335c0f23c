"""Tests for connav.world.render: pinhole rays, depth, texture/vertex/face colours, object ids,
misses, top-down views and ray casting; and the target images of connav.world.targets."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import trimesh
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from PIL import Image

from conftest import World, box_mesh, coloured_box
from connav.config import TargetImageConfig
from connav.geometry import GridSpec
from connav.world.render import Renderer, pinhole_directions, topdown
from connav.world.scene import Scene
from connav.world.targets import render_closeup, target_viewpoint

ORIGIN = np.zeros(3)


def renderer_of(meshes: dict[str, trimesh.Trimesh]) -> Renderer:
    return Renderer(Scene(meshes=meshes, objects=[]))


def pixel_offsets(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Column and row offsets of pixel centres from the image centre, ``(H, W)`` each."""
    cc, rr = np.meshgrid(np.arange(width) + 0.5 - width / 2, np.arange(height) + 0.5 - height / 2)
    return cc, rr


def focal(width: int, hfov_deg: float) -> float:
    return width / 2 / math.tan(math.radians(hfov_deg) / 2)


def facing_quad(x: float, y0: float, y1: float, z0: float, z1: float, **kw: Any) -> trimesh.Trimesh:
    """A quad in the plane ``x`` (facing a camera at the origin looking along +x); corner 0 is
    (y1, z0) — the bottom left as the camera sees it — then counter-clockwise."""
    v = [[x, y1, z0], [x, y0, z0], [x, y0, z1], [x, y1, z1]]
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False, **kw)


def textured_quad(
    x: float, y0: float, y1: float, z0: float, z1: float, tex: np.ndarray
) -> trimesh.Trimesh:
    """u runs from the image's left edge (y1) to its right (y0), v from bottom (z0) to top."""
    m = facing_quad(x, y0, y1, z0, z1)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=float)
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(tex))
    m.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    return m


# ---------------------------------------------------------------- pinhole rays


def test_pinhole_directions_by_hand() -> None:
    # 4×2 pixels, hfov 90°: f = 2 px; column offsets -1.5..1.5, row offsets ±0.5.
    d = pinhole_directions(4, 2, 90.0).reshape(2, 4, 3)
    raw = np.array(
        [
            [[2, 1.5, 0.5], [2, 0.5, 0.5], [2, -0.5, 0.5], [2, -1.5, 0.5]],
            [[2, 1.5, -0.5], [2, 0.5, -0.5], [2, -0.5, -0.5], [2, -1.5, -0.5]],
        ]
    )
    np.testing.assert_allclose(d, raw / np.linalg.norm(raw, axis=-1, keepdims=True), atol=1e-6)
    assert pinhole_directions(4, 2, 90.0).dtype == np.float32


@pytest.mark.parametrize(("w", "h", "hfov"), [(64, 48, 70.0), (128, 128, 70.0), (10, 20, 120.0)])
def test_pinhole_even_sizes_symmetric(w: int, h: int, hfov: float) -> None:
    d = pinhole_directions(w, h, hfov).reshape(h, w, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-6)
    # Mirror symmetry left/right and top/bottom.
    np.testing.assert_allclose(d[:, ::-1, 1], -d[:, :, 1], atol=1e-6)
    np.testing.assert_allclose(d[::-1, :, 2], -d[:, :, 2], atol=1e-6)
    np.testing.assert_allclose(d[:, ::-1, 0], d[:, :, 0], atol=1e-6)
    # The central 2×2 pixels average to +x.
    centre = d[h // 2 - 1 : h // 2 + 1, w // 2 - 1 : w // 2 + 1].reshape(-1, 3).mean(axis=0)
    np.testing.assert_allclose(centre / np.linalg.norm(centre), [1, 0, 0], atol=1e-6)
    # Left is +y, top is +z (REP 103 camera frame).
    assert d[0, 0, 1] > 0 and d[0, 0, 2] > 0 and d[-1, -1, 1] < 0 and d[-1, -1, 2] < 0


def test_pinhole_odd_size_centre_is_forward() -> None:
    d = pinhole_directions(33, 21, 60.0).reshape(21, 33, 3)
    np.testing.assert_allclose(d[10, 16], [1, 0, 0], atol=1e-7)


@pytest.mark.parametrize(("w", "hfov"), [(64, 70.0), (128, 90.0), (2000, 60.0)])
def test_pinhole_corner_rays_at_half_fov(w: int, hfov: float) -> None:
    d = pinhole_directions(w, 2, hfov).reshape(2, w, 3)
    half = math.radians(hfov) / 2
    # The outermost pixel centres sit half a pixel inside the image edge at ±hfov/2.
    expect = math.atan((w - 1) / w * math.tan(half))
    az = np.arctan2(d[..., 1], d[..., 0])
    np.testing.assert_allclose(az[:, 0], expect, atol=1e-6)
    np.testing.assert_allclose(az[:, -1], -expect, atol=1e-6)
    assert abs(az[0, 0] - half) < math.atan(1 / w * math.tan(half)) + 1e-6
    # Consecutive columns step through equal distances on the image plane.
    np.testing.assert_allclose(np.diff(np.tan(az[0])), -2 * math.tan(half) / w, rtol=2e-3)


@pytest.mark.parametrize(("w", "h", "hfov"), [(0, 4, 60), (4, -1, 60), (4, 4, 0), (4, 4, 180)])
def test_pinhole_refuses_bad_cameras(w: int, h: int, hfov: float) -> None:
    with pytest.raises(ValueError, match="camera needs"):
        pinhole_directions(w, h, hfov)


# ---------------------------------------------------------------- depth


@pytest.fixture(scope="module")
def box_room() -> Renderer:
    """Four 100 m tall walls around the origin: +x at 2 m, +y at 3 m, -x at 4 m, -y at 5 m."""
    big = 50.0
    return renderer_of(
        {
            "px": box_mesh((2, -big, -big), (2.2, big, big)),
            "py": box_mesh((-big, 3, -big), (big, 3.2, big)),
            "nx": box_mesh((-4.2, -big, -big), (-4, big, big)),
            "ny": box_mesh((-big, -5.2, -big), (big, -5, big)),
        }
    )


@pytest.mark.parametrize(("yaw", "dist"), [(0.0, 2.0), (90.0, 3.0), (180.0, 4.0), (-90.0, 5.0)])
def test_depth_of_a_wall_is_z_depth(box_room: Renderer, yaw: float, dist: float) -> None:
    w, h, hfov = 40, 30, 40.0  # narrow enough that each view sees one wall
    view = box_room.render_look(ORIGIN, math.radians(yaw), 0.0, w, h, hfov)
    assert view.depth_m.shape == (h, w) and view.depth_m.dtype == np.float32
    np.testing.assert_allclose(view.depth_m, dist, rtol=1e-5)
    assert np.all(view.object_id == -1)
    # The ray lengths are d / cos(angle to the optical axis), computed here from scratch.
    cc, rr = pixel_offsets(w, h)
    f = focal(w, hfov)
    cos = f / np.sqrt(f**2 + cc**2 + rr**2)
    _, dirs = box_room.look_rays(ORIGIN, math.radians(yaw), 0.0, w, h, hfov)
    hits = box_room.cast(np.zeros_like(dirs), dirs)
    np.testing.assert_allclose(hits.distance_m.reshape(h, w), dist / cos, rtol=1e-5)
    assert np.all(hits.distance_m > dist - 1e-5)


def test_pitch_looks_down_and_misses_are_zero_black() -> None:
    floor = trimesh.Trimesh(
        [[-1e3, -1e3, 0], [1e3, -1e3, 0], [1e3, 1e3, 0], [-1e3, 1e3, 0]],
        [[0, 1, 2], [0, 2, 3]],
        process=False,
    )
    r = renderer_of({"floor": floor})
    w, h, hfov, pitch, eye_z = 33, 33, 90.0, math.radians(-20.0), 1.5
    view = r.render_look(np.array([0.0, 0.0, eye_z]), 0.7, pitch, w, h, hfov)
    _, rr = pixel_offsets(w, h)
    f = focal(w, hfov)
    # Unnormalised ray = f·forward − cc·left − rr·up with forward = (cos p, 0, sin p),
    # up = (−sin p, 0, cos p); its z, and the z-depth of its floor hit, follow.
    ray_z = f * math.sin(pitch) - rr * math.cos(pitch)
    hit = ray_z < -1e-9
    expect = np.where(hit, -eye_z * f / np.where(hit, ray_z, -1.0), 0.0)
    near = hit & (expect < 40)
    np.testing.assert_allclose(view.depth_m[near], expect[near], rtol=1e-4)
    assert np.all(view.depth_m[hit & (expect < 500)] > 0)  # the floor ends at 1 km
    # The centre pixel looks 20° down: depth = 1.5 / sin 20°.
    assert view.depth_m[16, 16] == pytest.approx(eye_z / math.sin(math.radians(20)), rel=1e-5)
    miss = ray_z >= 0
    assert miss.sum() >= w * 3  # the top rows see the sky
    assert np.all(view.depth_m[miss] == 0) and np.all(view.rgb[miss] == 0)
    assert np.all(view.object_id[miss] == -1)
    assert np.all(view.rgb[near].max(axis=-1) > 0)


# ---------------------------------------------------------------- colours

W_TEX, HFOV_TEX, X_QUAD = 96, 90.0, 2.0
CHECKER_DIM = np.array(
    [[[120, 0, 0], [0, 120, 0]], [[0, 0, 120], [120, 120, 0]]], dtype=np.uint8
)  # rows top to bottom
STRIPES = np.zeros((3, 5, 3), dtype=np.uint8)  # a non-square texture, 15 distinct texels
for _i in range(3):
    for _j in range(5):
        STRIPES[_i, _j] = (40 * (_i + 1), 24 * _j, 120 - 20 * _j)


def _hit_yz(w: int, hfov: float, x: float) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel of a camera at the origin looking along +x meets the plane ``x``."""
    cc, rr = pixel_offsets(w, w)
    f = focal(w, hfov)
    return -cc * x / f, -rr * x / f


def _expected_texel(
    tex: np.ndarray, y: np.ndarray, z: np.ndarray, y0: float, y1: float, margin: float
) -> tuple[np.ndarray, np.ndarray]:
    """Texel colour under each hit of the quad ``y0..y1 × -0.5..0.5`` and a mask of hits well
    inside a texel (``margin`` [m] from every texel edge)."""
    th, tw = tex.shape[:2]
    u = (y1 - y) / (y1 - y0)
    v = z + 0.5
    inside = (u > 0) & (u < 1) & (v > 0) & (v < 1)
    col = np.clip(np.floor(u * tw), 0, tw - 1).astype(int)
    row = np.clip(np.floor((1 - v) * th), 0, th - 1).astype(int)
    du = np.abs(u * tw - np.round(u * tw)) / tw * (y1 - y0)
    dv = np.abs(v * th - np.round(v * th)) / th
    clean = inside & (du > margin) & (dv > margin)
    return tex[row, col], clean


def test_texture_lookup_checker_and_non_square() -> None:
    """Two textured quads of different texture sizes (one padded stack) next to each other,
    against the same geometry with a solid texture of value 120: each pixel's colour is the
    texel under it times the shading the solid version shows."""
    quads = {
        "a": (0.1, 1.1, CHECKER_DIM),  # the left half of the image
        "b": (-1.1, -0.1, STRIPES),  # the right half
    }
    solid = np.full((1, 1, 3), 120, dtype=np.uint8)
    tex_r = renderer_of(
        {k: textured_quad(X_QUAD, y0, y1, -0.5, 0.5, t) for k, (y0, y1, t) in quads.items()}
    )
    ref_r = renderer_of(
        {k: textured_quad(X_QUAD, y0, y1, -0.5, 0.5, solid) for k, (y0, y1, _) in quads.items()}
    )
    view = tex_r.render_look(ORIGIN, 0.0, 0.0, W_TEX, W_TEX, HFOV_TEX).rgb.astype(float)
    ref = ref_r.render_look(ORIGIN, 0.0, 0.0, W_TEX, W_TEX, HFOV_TEX).rgb.astype(float)
    y, z = _hit_yz(W_TEX, HFOV_TEX, X_QUAD)
    pixel_m = X_QUAD / focal(W_TEX, HFOV_TEX)
    checked = 0
    for y0, y1, tex in quads.values():
        texel, clean = _expected_texel(tex, y, z, y0, y1, 0.75 * pixel_m)
        expect = texel.astype(float) / 120.0 * ref
        assert np.abs(view[clean] - expect[clean]).max() <= 1.5
        # Every texel is sampled somewhere.
        seen = {tuple(c) for c in texel[clean]}
        assert seen == {tuple(c) for c in tex.reshape(-1, 3)}
        checked += int(clean.sum())
    assert checked > 0.5 * 2 * (1 / pixel_m) ** 2
    # The shading gain is sane: the solid quad is neither black nor saturated.
    assert 0.5 * 120 < ref[W_TEX // 2, W_TEX // 4, 0] < 1.3 * 120


def test_texture_quadrants_hand_checked() -> None:
    r = renderer_of({"a": textured_quad(X_QUAD, -0.5, 0.5, -0.5, 0.5, CHECKER_DIM)})
    rgb = r.render_look(ORIGIN, 0.0, 0.0, W_TEX, W_TEX, HFOV_TEX).rgb
    # The 1 m quad spans the middle 24 pixels (f = 48 px at 2 m): sample the middle of each
    # quadrant. The image shows the texture upright: its top-left texel top left.
    c = W_TEX // 2
    quadrant = {(c - 6, c - 6): 0, (c - 6, c + 6): 1, (c + 6, c - 6): 2, (c + 6, c + 6): 3}
    for (row, col), k in quadrant.items():
        on = CHECKER_DIM.reshape(-1, 3)[k] > 0
        px = rgb[row, col]
        assert np.all(px[on] > 60) and np.all(px[~on] == 0), ((row, col), px)
    assert np.all(rgb[5, 5] == 0)  # outside the quad: a miss


def test_texture_repeats_outside_unit_uvs() -> None:
    m = facing_quad(X_QUAD, -0.5, 0.5, -0.5, 0.5)
    uv = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], dtype=float)  # the checker twice over
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(CHECKER_DIM))
    m.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
    rgb = renderer_of({"a": m}).render_look(ORIGIN, 0.0, 0.0, W_TEX, W_TEX, HFOV_TEX).rgb
    c = W_TEX // 2
    # Quarter-quad steps of 6 px: the top-left 6×6 block is texel (0, 0), then (0, 1), ...
    row = c - 9
    expect = [0, 1, 0, 1]  # red, green, red, green along the top row of blocks
    for k, col in enumerate((c - 9, c - 3, c + 3, c + 9)):
        on = CHECKER_DIM.reshape(-1, 3)[expect[k]] > 0
        assert np.all(rgb[row, col][on] > 60) and np.all(rgb[row, col][~on] == 0)


def test_vertex_colours_interpolate() -> None:
    # Red along the left edge (y = +1), blue along the right (y = -1).
    red, blue = [200, 0, 0, 255], [0, 0, 200, 255]
    m = facing_quad(X_QUAD, -1.0, 1.0, -1.0, 1.0, vertex_colors=[red, blue, blue, red])
    w = 64
    rgb = renderer_of({"a": m}).render_look(ORIGIN, 0.0, 0.0, w, w, HFOV_TEX).rgb.astype(float)
    y, z = _hit_yz(w, HFOV_TEX, X_QUAD)
    on = (np.abs(y) < 0.95) & (np.abs(z) < 0.95)
    total = rgb[..., 0] + rgb[..., 2]
    frac = rgb[..., 0][on] / total[on]
    np.testing.assert_allclose(frac, (y[on] + 1) / 2, atol=0.02)
    assert np.all(rgb[..., 1][on] == 0)
    # Along one row the shading is smooth, so red falls steadily from left to right.
    mid = rgb[w // 2 + 3, 17:47, 0]  # the quad spans columns 16..47
    assert np.all(np.diff(mid) <= 0.5) and mid[0] > mid[-1] + 50


def test_face_colours() -> None:
    m = facing_quad(X_QUAD, -1.0, 1.0, -1.0, 1.0)
    # Face 0 = corners (y, z) (1,-1), (-1,-1), (-1,1): below the diagonal z = -y as seen.
    fc = np.array([[180, 0, 0, 255], [0, 180, 0, 255]], dtype=np.uint8)
    m.visual = trimesh.visual.ColorVisuals(m, face_colors=fc)
    w = 64
    rgb = renderer_of({"a": m}).render_look(ORIGIN, 0.0, 0.0, w, w, HFOV_TEX).rgb
    y, z = _hit_yz(w, HFOV_TEX, X_QUAD)
    inside = (np.abs(y) < 0.95) & (np.abs(z) < 0.95)
    px = X_QUAD / focal(w, HFOV_TEX)
    face0 = inside & (z + y < -2 * px)
    face1 = inside & (z + y > 2 * px)
    assert face0.sum() > 300 and face1.sum() > 300
    assert np.all(rgb[face0][:, 0] > 90) and np.all(rgb[face0][:, 1:] == 0)
    assert np.all(rgb[face1][:, 1] > 90) and np.all(rgb[face1][:, [0, 2]] == 0)


def test_shading_is_two_sided() -> None:
    fc = np.tile(np.array([150, 150, 150, 255], dtype=np.uint8), (2, 1))
    front = facing_quad(X_QUAD, -1.0, 1.0, -1.0, 1.0)
    back = trimesh.Trimesh(front.vertices, front.faces[:, ::-1], process=False)
    for m in (front, back):
        m.visual = trimesh.visual.ColorVisuals(m, face_colors=fc)
    a = renderer_of({"q": front}).render_look(ORIGIN, 0.0, 0.0, 32, 32, 60.0).rgb
    b = renderer_of({"q": back}).render_look(ORIGIN, 0.0, 0.0, 32, 32, 60.0).rgb
    np.testing.assert_array_equal(a, b)
    assert a[16, 16, 0] > 75


def test_house_texture_renders_its_colour() -> None:
    from connav.world.houses import textured_part

    colour = (200, 200, 200)
    quad = facing_quad(X_QUAD, -1.0, 1.0, -1.0, 1.0)
    tex = textured_part(quad, np.eye(4), np.full((4, 4, 3), 200, dtype=np.uint8), 1.0)
    painted = quad.copy()
    painted.visual = trimesh.visual.ColorVisuals(
        painted, face_colors=np.tile([*colour, 255], (2, 1))
    )
    a = renderer_of({"q": tex}).render_look(ORIGIN, 0.0, 0.0, 16, 16, 60.0).rgb
    b = renderer_of({"q": painted}).render_look(ORIGIN, 0.0, 0.0, 16, 16, 60.0).rgb
    np.testing.assert_allclose(a.astype(int), b.astype(int), atol=2)


# ---------------------------------------------------------------- object ids


def test_object_id_buffer_is_the_object_facing_the_camera() -> None:
    s = Scene(
        meshes={
            "wall": box_mesh((5, -20, -20), (5.2, 20, 20)),
            "obj0007_box": coloured_box((2, -0.5, -0.5), (2.5, 0.5, 0.5), (10, 200, 10)),
        },
        objects=[],
    )
    w, hfov = 40, 90.0  # f = 20 px: the box's 1 m face at 2 m spans 10 × 10 pixels
    view = Renderer(s).render_look(ORIGIN, 0.0, 0.0, w, w, hfov)
    y, z = _hit_yz(w, hfov, 2.0)
    on_box = (np.abs(y) < 0.5) & (np.abs(z) < 0.5)
    assert on_box.sum() == 100
    np.testing.assert_array_equal(view.object_id, np.where(on_box, 7, -1))
    np.testing.assert_allclose(view.depth_m, np.where(on_box, 2.0, 5.0), rtol=1e-5)
    assert np.all(view.rgb[on_box][:, 1] > view.rgb[on_box][:, 0])  # the green box


def test_hide_object_renders_the_scene_without_it() -> None:
    wall = coloured_box((5, -20, -20), (5.2, 20, 20), (200, 200, 200))
    box = coloured_box((2, -0.5, -0.5), (2.5, 0.5, 0.5), (10, 200, 10))
    with_box = Renderer(Scene({"wall": wall, "obj0007_box": box}, []))
    without = Renderer(Scene({"wall": wall}, []))
    w, hfov = 40, 90.0
    hidden = with_box.render_look(ORIGIN, 0.0, 0.0, w, w, hfov, hide_object=7)
    ref = without.render_look(ORIGIN, 0.0, 0.0, w, w, hfov)
    np.testing.assert_array_equal(hidden.object_id, ref.object_id)
    np.testing.assert_allclose(hidden.depth_m, ref.depth_m, atol=1e-3)
    np.testing.assert_array_equal(hidden.rgb, ref.rgb)
    # Hiding another id changes nothing.
    shown = with_box.render_look(ORIGIN, 0.0, 0.0, w, w, hfov, hide_object=8)
    assert (shown.object_id == 7).sum() == 100


def test_object_id_in_the_tiny_scene(tiny: World) -> None:
    # From (1.75, 1.05) looking along +x at camera height, straight ahead is the pillar
    # (object 2) 1.2 m away.
    view = tiny.renderer.render_look(np.array([1.75, 1.05, 0.5]), 0.0, 0.0, 33, 33, 40.0)
    assert view.object_id[16, 16] == 2
    assert view.depth_m[16, 16] == pytest.approx(1.2, abs=1e-4)
    assert set(np.unique(view.object_id)) == {-1, 2}


# ---------------------------------------------------------------- top-down


def test_topdown_shape_and_content() -> None:
    def floor_quad(y0: float, y1: float, rgb: tuple[int, int, int]) -> trimesh.Trimesh:
        m = trimesh.Trimesh(
            [[0, y0, 0], [3.5, y0, 0], [3.5, y1, 0], [0, y1, 0]], [[0, 1, 2], [0, 2, 3]]
        )
        m.visual = trimesh.visual.ColorVisuals(m, face_colors=np.tile([*rgb, 255], (2, 1)))
        return m

    r = renderer_of(
        {
            "floor_a": floor_quad(0.0, 1.0, (200, 0, 0)),
            "floor_b": floor_quad(1.0, 2.0, (0, 200, 0)),
            "obj0003_box": coloured_box((2.0, 0.0, 0.0), (2.5, 0.5, 1.0), (0, 0, 200)),
        }
    )
    grid = GridSpec(0.0, 0.0, 0.5, rows=4, cols=8)
    img = topdown(r, grid, eye_z_m=2.0)
    assert img.shape == (4, 8, 3) and img.dtype == np.uint8
    level = int(img[0, 0, 0])
    assert level > 100
    expect = np.zeros((4, 8, 3), dtype=int)
    expect[:2, :7, 0] = level  # row 0 is the lowest y: red
    expect[2:, :7, 1] = level
    expect[0, 4] = (0, 0, level)  # the box top at x 2..2.5, y 0..0.5
    # col 7 (x 3.5..4) is past the floor: black
    np.testing.assert_array_equal(img, expect)


# ---------------------------------------------------------------- cast

BOX = 5.0
PLANE_Z = -100.0  # far below every origin of the box tests


@pytest.fixture(scope="module")
def big_box() -> Renderer:
    return renderer_of(
        {
            "box": box_mesh((-BOX, -BOX, -BOX), (BOX, BOX, BOX)),
            "plane": trimesh.Trimesh(
                [
                    [-200, -200, PLANE_Z],
                    [200, -200, PLANE_Z],
                    [200, 200, PLANE_Z],
                    [-200, 200, PLANE_Z],
                ],
                [[0, 1, 2], [0, 2, 3]],
            ),
        }
    )


def _slab_exit(o: np.ndarray, d: np.ndarray) -> float:
    t = [(math.copysign(BOX, di) - oi) / di for oi, di in zip(o, d) if abs(di) > 1e-12]
    return min(t)


def _slab_entry(o: np.ndarray, d: np.ndarray) -> float:
    lo, hi = -math.inf, math.inf
    for oi, di in zip(o, d):
        if abs(di) < 1e-12:
            assert -BOX <= oi <= BOX
            continue
        a, b = (-BOX - oi) / di, (BOX - oi) / di
        lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
    assert lo <= hi
    return lo


unit = st.floats(-1, 1, allow_nan=False)
vec3 = st.tuples(unit, unit, unit).map(np.array)


@settings(max_examples=150, deadline=None)
@given(o=vec3, d=vec3)
def test_cast_from_inside_a_box(big_box: Renderer, o: np.ndarray, d: np.ndarray) -> None:
    assume(np.linalg.norm(d) > 1e-3)
    o = o * (BOX - 0.5)
    d = d / np.linalg.norm(d)
    hits = big_box.cast(o[None], d[None])
    assert hits.hit[0]
    t = _slab_exit(o, d)
    assert hits.distance_m[0] == pytest.approx(t, abs=1e-4)
    p = o + hits.distance_m[0] * d
    assert np.abs(p).max() == pytest.approx(BOX, abs=1e-4)


@settings(max_examples=150, deadline=None)
@given(aim=vec3, away=vec3, far=st.floats(BOX * 1.8, 30.0))
def test_cast_from_outside_a_box(
    big_box: Renderer, aim: np.ndarray, away: np.ndarray, far: float
) -> None:
    assume(np.linalg.norm(away) > 1e-3)
    away = away / np.linalg.norm(away)
    origin = away * far  # outside: |origin| > sqrt(3) · BOX
    target = aim * (BOX - 0.5)
    d = (target - origin) / np.linalg.norm(target - origin)
    hits = big_box.cast(origin[None], d[None])
    assert hits.hit[0]
    t = _slab_entry(origin, d)
    assert hits.distance_m[0] == pytest.approx(t, abs=1e-4)
    p = origin + hits.distance_m[0] * d
    assert np.abs(p).max() == pytest.approx(BOX, abs=1e-4)
    # Barycentric weights of a hit lie in the triangle.
    u, v = float(hits.u[0]), float(hits.v[0])
    assert -1e-6 <= u <= 1 + 1e-6 and -1e-6 <= v <= 1 + 1e-6 and u + v <= 1 + 1e-6


@settings(max_examples=100, deadline=None)
@given(
    x=st.floats(-20, 20),
    y=st.floats(-20, 20),
    h=st.floats(0.5, 10.0),
    dx=st.floats(-1, 1),
    dy=st.floats(-1, 1),
)
def test_cast_down_onto_a_plane(
    big_box: Renderer, x: float, y: float, h: float, dx: float, dy: float
) -> None:
    d = np.array([dx, dy, -1.0])
    d /= np.linalg.norm(d)
    o = np.array([x, y, PLANE_Z + h])
    hits = big_box.cast(o[None], d[None])
    assert hits.hit[0]
    t = h / -d[2]
    assert hits.distance_m[0] == pytest.approx(t, rel=1e-5)
    assert o[2] + hits.distance_m[0] * d[2] == pytest.approx(PLANE_Z, abs=1e-4)


def test_cast_misses_and_shapes(big_box: Renderer) -> None:
    o = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 0.0]])
    d = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    hits = big_box.cast(o, d)
    assert hits.hit.tolist() == [False, True]
    assert hits.face[0] == -1 and math.isinf(hits.distance_m[0])
    assert hits.distance_m[1] == pytest.approx(BOX)
    empty = big_box.cast(np.zeros((0, 3)), np.zeros((0, 3)))
    assert empty.face.shape == (0,) and empty.distance_m.shape == (0,)
    with pytest.raises(ValueError, match="cast needs"):
        big_box.cast(np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="cast needs"):
        big_box.cast(np.zeros((2, 2)), np.zeros((2, 2)))


# ---------------------------------------------------------------- target images


def test_target_images_show_their_target(house: World) -> None:
    cfg = TargetImageConfig()
    targets = house.scene.targets
    picks = [targets[i] for i in np.linspace(0, len(targets) - 1, 6).astype(int)]
    for obj in picks:
        view = target_viewpoint(obj, house.nav, house.renderer, np.random.default_rng(obj.id))
        img = render_closeup(house.renderer, view, cfg)
        assert img.shape == (224, 224, 3) and img.dtype == np.uint8
        assert img.std() > 5  # not a blank frame
        eye = np.array(view.eye)
        assert math.dist(eye[:2], obj.centre[:2]) == pytest.approx(cfg.distance_m, abs=1e-6)
        cell = house.nav.grid.world_to_cell(eye[None, :2])[0]
        assert house.nav.free_floor[cell[0], cell[1]]
        look = house.renderer.render_look(eye, view.yaw_rad, view.pitch_rad, 224, 224, 60.0)
        np.testing.assert_array_equal(look.rgb, img)
        # The camera aims at the object's centre, which it sees unoccluded.
        assert obj.id in look.object_id[110:114, 110:114], (obj.id, obj.name)
        assert (look.object_id[80:144, 80:144] == obj.id).mean() > 0.1, (obj.id, obj.name)
        # The same seed gives the same viewpoint.
        again = target_viewpoint(obj, house.nav, house.renderer, np.random.default_rng(obj.id))
        assert again == view
