"""A pinhole RGB-D camera by ray casting with Embree (``embreex``).

One Embree scene holds every triangle of a :class:`~connav.world.scene.Scene`. Each ray's hit
gives the triangle and its barycentric coordinates, from which the colour comes: a texture
look-up through the corners' UVs (GLB textures, wrapped as glTF's default ``REPEAT``),
interpolated vertex colours, or face colours. Shading is Lambert from one directional light
plus ambient plus a weak head-light term, two-sided. Depth is z-depth along the optical axis
[m], ``0`` where a ray hits nothing. Everything is vectorised over rays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import trimesh
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from connav.config import CameraConfig
from connav.errors import is_int
from connav.geometry import SE2, GridSpec
from connav.world.scene import Scene

_MAX_TEXTURE_PX = 1024
_LIGHT_DIR = np.array([0.35, 0.55, 0.76])  # towards the light, roughly from above
_LIGHT_DIR = _LIGHT_DIR / np.linalg.norm(_LIGHT_DIR)
_AMBIENT, _DIFFUSE, _HEADLIGHT = 0.55, 0.35, 0.35


@dataclass(frozen=True)
class Hits:
    """Result of casting ``N`` rays."""

    face: np.ndarray  # (N,) int32 triangle index, -1 for a miss
    distance_m: np.ndarray  # (N,) float32 ray parameter for unit directions, inf on a miss
    u: np.ndarray  # (N,) float32 barycentric weight of corner 1
    v: np.ndarray  # (N,) float32 barycentric weight of corner 2

    @property
    def hit(self) -> np.ndarray:
        return self.face >= 0


@dataclass(frozen=True)
class View:
    """One rendered view."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth_m: np.ndarray  # (H, W) float32 z-depth [m], 0 = no return
    object_id: np.ndarray  # (H, W) int32 ground-truth object per pixel, -1 = structure/none


def _texture_array(image: object) -> np.ndarray | None:
    if image is None:
        return None
    from PIL import Image

    if not isinstance(image, Image.Image):
        return None
    img = image.convert("RGB")
    if max(img.size) > _MAX_TEXTURE_PX:
        scale = _MAX_TEXTURE_PX / max(img.size)
        img = img.resize((max(1, int(img.size[0] * scale)), max(1, int(img.size[1] * scale))))
    return np.asarray(img, dtype=np.uint8)


def _mesh_colours(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Per-corner RGB in [0, 1] ``(F, 3, 3)``, texture ``(H, W, 3)`` or None, corner UVs."""
    n_faces = len(mesh.faces)
    uv = np.zeros((n_faces, 3, 2), dtype=np.float32)
    visual = mesh.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        material = visual.material
        image = getattr(material, "baseColorTexture", None) or getattr(material, "image", None)
        factor = getattr(material, "baseColorFactor", None)
        if factor is None:
            factor = getattr(material, "diffuse", None)
        base = np.ones(3) if factor is None else np.asarray(factor, dtype=np.float64)[:3] / 255.0
        tex = _texture_array(image)
        corner = np.broadcast_to(base, (n_faces, 3, 3)).astype(np.float32)
        if tex is not None and visual.uv is not None and len(visual.uv) == len(mesh.vertices):
            uv = np.asarray(visual.uv, dtype=np.float32)[mesh.faces]
            return corner, tex, uv
        return corner, None, uv
    if isinstance(visual, trimesh.visual.ColorVisuals):
        if visual.kind == "vertex":
            vc = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
            return vc[mesh.faces], None, uv
        fc = np.asarray(visual.face_colors, dtype=np.float32)[:, :3] / 255.0
        return np.repeat(fc[:, None, :], 3, axis=1), None, uv
    grey = np.full((n_faces, 3, 3), 0.7, dtype=np.float32)
    return grey, None, uv


class Renderer:
    """Casts rays into one scene; renders views for a camera config."""

    def __init__(self, scene: Scene) -> None:
        tris, corner_rgb, corner_uv, face_tex, face_obj = [], [], [], [], []
        textures: list[np.ndarray] = []
        object_ids = scene.face_object_ids()
        for name in sorted(scene.meshes):
            mesh = scene.meshes[name]
            if len(mesh.faces) == 0:
                continue
            tris.append(np.asarray(mesh.triangles, dtype=np.float32))
            rgb, tex, uv = _mesh_colours(mesh)
            corner_rgb.append(rgb)
            corner_uv.append(uv)
            if tex is None:
                face_tex.append(np.full(len(mesh.faces), -1, dtype=np.int32))
            else:
                face_tex.append(np.full(len(mesh.faces), len(textures), dtype=np.int32))
                textures.append(tex)
            face_obj.append(object_ids[name])
        self.triangles = np.concatenate(tris)  # (F, 3, 3) float32
        self.corner_rgb = np.concatenate(corner_rgb)
        self.corner_uv = np.concatenate(corner_uv)
        self.face_texture = np.concatenate(face_tex)
        self.face_object = np.concatenate(face_obj).astype(np.int32)
        normals = np.cross(
            self.triangles[:, 1] - self.triangles[:, 0], self.triangles[:, 2] - self.triangles[:, 0]
        )
        norm = np.linalg.norm(normals, axis=1, keepdims=True)
        self.face_normal = (normals / np.maximum(norm, 1e-12)).astype(np.float32)
        # Per-face constants, so that shading a hit is a handful of gathers.
        self.face_rgb = self.corner_rgb.mean(axis=1).astype(np.float32)
        spread = np.abs(self.corner_rgb - self.face_rgb[:, None, :]).max(axis=(1, 2))
        self.face_varying = spread > 1e-4
        self._any_varying = bool(np.any(self.face_varying))
        # One padded stack of textures so that a look-up is a single fancy index.
        if textures:
            h = max(t.shape[0] for t in textures)
            w = max(t.shape[1] for t in textures)
            self.tex_stack = np.zeros((len(textures), h, w, 3), dtype=np.uint8)
            self.tex_size = np.zeros((len(textures), 2), dtype=np.int64)
            for i, t in enumerate(textures):
                self.tex_stack[i, : t.shape[0], : t.shape[1]] = t
                self.tex_size[i] = t.shape[:2]
        else:
            self.tex_stack = np.zeros((1, 1, 1, 3), dtype=np.uint8)
            self.tex_size = np.ones((1, 2), dtype=np.int64)
        # Everything shading needs, packed per face so that a hit costs one gather: rgb,
        # normal, uv0, uv1 - uv0, uv2 - uv0, texture width and height [px]. Untextured faces
        # point at one white texel, so every hit takes the same path.
        tex_h, tex_w = self.tex_stack.shape[1], self.tex_stack.shape[2]
        textured = self.face_texture >= 0
        t = np.maximum(self.face_texture, 0)
        size = np.where(textured[:, None], self.tex_size[t][:, ::-1], 1).astype(np.float32)
        self.face_data = np.concatenate(
            [
                self.face_rgb,
                self.face_normal,
                self.corner_uv[:, 0],
                self.corner_uv[:, 1] - self.corner_uv[:, 0],
                self.corner_uv[:, 2] - self.corner_uv[:, 0],
                size,
            ],
            axis=1,
        ).astype(np.float32)
        self.face_tex_base = np.where(textured, 1 + t * tex_h * tex_w, 0).astype(np.int64)
        self._tex_w = np.where(textured, tex_w, 1).astype(np.int64)
        white = np.full((1, 3), 255, dtype=np.uint8)
        self.tex_flat = np.concatenate([white, self.tex_stack.reshape(-1, 3)])
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self._embree, self.triangles)
        self._ray_cache: dict[tuple[int, int, float], np.ndarray] = {}
        self._depth_rays: dict[tuple[int, int, float, int], tuple[np.ndarray, np.ndarray]] = {}

    @property
    def n_faces(self) -> int:
        return len(self.triangles)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> Hits:
        """First hits of rays with unit ``directions`` ``(N, 3)`` from ``origins`` ``(N, 3)``."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if o.shape != d.shape or o.ndim != 2 or o.shape[1] != 3:
            raise ValueError(f"cast needs (N, 3) origins and directions, got {o.shape}, {d.shape}")
        if len(o) == 0:
            e = np.zeros(0, dtype=np.float32)
            return Hits(np.zeros(0, dtype=np.int32), e, e, e)
        r = self._embree.run(o, d, output=1)
        face = np.asarray(r["primID"], dtype=np.int32)
        dist = np.where(face >= 0, r["tfar"], np.inf).astype(np.float32)
        return Hits(face, dist, np.asarray(r["u"]), np.asarray(r["v"]))

    def cast_past(self, origins: np.ndarray, directions: np.ndarray, object_id: int) -> Hits:
        """First hits that do not belong to ``object_id``: rays that meet it go on through."""
        d = np.asarray(directions, dtype=np.float32)
        here = np.array(origins, dtype=np.float32)  # where each ray starts its next leg
        hits = self.cast(here, d)
        face, dist, u, v = hits.face.copy(), hits.distance_m.copy(), hits.u.copy(), hits.v.copy()
        travelled = np.zeros(len(face), dtype=np.float32)
        for _ in range(16):  # an object is crossed by a few surfaces at most
            again = np.nonzero((face >= 0) & (self.face_object[np.maximum(face, 0)] == object_id))[
                0
            ]
            if len(again) == 0:
                break
            step = dist[again] + 1e-4
            travelled[again] += step
            here[again] += d[again] * step[:, None]
            h = self.cast(here[again], d[again])
            face[again], u[again], v[again] = h.face, h.u, h.v
            dist[again] = h.distance_m
        total = np.where(face >= 0, dist + travelled, np.inf).astype(np.float32)
        return Hits(face, total, u, v)

    def shade(self, hits: Hits, directions: np.ndarray) -> np.ndarray:
        """Colours ``(N, 3)`` uint8 of the hits; misses are black."""
        hit = hits.hit
        f = np.where(hit, hits.face, 0)
        u, v = hits.u[:, None], hits.v[:, None]
        d = self.face_data[f]
        colour = d[:, 0:3]
        if self._any_varying:  # vertex colours: interpolate only where they differ
            k = np.nonzero(self.face_varying[f])[0]
            c = self.corner_rgb[f[k]]
            colour[k] = c[:, 0] + u[k] * (c[:, 1] - c[:, 0]) + v[k] * (c[:, 2] - c[:, 0])
        uv = d[:, 6:8] + u * d[:, 8:10] + v * d[:, 10:12]
        uv -= np.floor(uv)  # glTF's default sampler wraps (REPEAT)
        w, h = d[:, 12], d[:, 13]
        col = np.minimum(uv[:, 0] * w, w - 1).astype(np.int64)
        # trimesh keeps OpenGL's convention: v = 0 is the bottom row of the image.
        row = np.minimum((1.0 - uv[:, 1]) * h, h - 1).astype(np.int64)
        texel = self.tex_flat[self.face_tex_base[f] + row * self._tex_w[f] + col]
        n = d[:, 3:6]
        cos_view = np.einsum("ij,ij->i", n, directions)
        # Two-sided: flip each normal towards the camera before the light term.
        lambert = np.maximum(np.where(cos_view > 0, -1.0, 1.0) * (n @ _LIGHT_DIR), 0.0)
        gain = _AMBIENT + _DIFFUSE * lambert + _HEADLIGHT * np.abs(cos_view)
        gain[~hit] = 0.0
        out = texel * (colour * gain[:, None]) + 0.5
        return np.clip(out, 0, 255).astype(np.uint8)

    def _local_rays(self, width_px: int, height_px: int, hfov_deg: float) -> np.ndarray:
        key = (width_px, height_px, float(hfov_deg))
        local = self._ray_cache.get(key)
        if local is None:
            local = pinhole_directions(width_px, height_px, hfov_deg)
            self._ray_cache[key] = local
        return local

    def look_rays(
        self,
        eye: np.ndarray,
        yaw_rad: float,
        pitch_rad: float,
        width_px: int,
        height_px: int,
        hfov_deg: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        local = self._local_rays(width_px, height_px, hfov_deg)
        dirs = local @ _camera_rotation(yaw_rad, pitch_rad).T
        origins = np.broadcast_to(np.asarray(eye, dtype=np.float32), dirs.shape)
        return origins, dirs

    def render(self, pose_world: SE2, camera: CameraConfig, hide_object: int | None = None) -> View:
        """RGB, depth and object ids of the robot camera at ``pose_world`` (see
        :meth:`render_look` for ``hide_object``)."""
        return self.render_look(
            np.array([pose_world.x_m, pose_world.y_m, camera.height_m]),
            pose_world.yaw_rad,
            math.radians(camera.pitch_deg),
            camera.width_px,
            camera.height_px,
            camera.hfov_deg,
            hide_object=hide_object,
        )

    def depth(self, pose_world: SE2, camera: CameraConfig, stride: int = 1) -> np.ndarray:
        """The z-depth of :meth:`render` ``(H, W)`` float32 [m] (0 = no return) without its
        colours, cast only through every ``stride``-th row and column of pixels (from the
        first); the other pixels are NaN (not measured). A consumer that reads only those
        pixels (the obstacle map) gets the full render's values for ~1/stride² of the rays."""
        if not is_int(stride) or stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        w, h = camera.width_px, camera.height_px
        key = (w, h, float(camera.hfov_deg), stride)
        sub = self._depth_rays.get(key)
        if sub is None:
            idx = (np.arange(0, h, stride)[:, None] * w + np.arange(0, w, stride)).ravel()
            sub = (idx, self._local_rays(w, h, camera.hfov_deg)[idx])
            self._depth_rays[key] = sub
        idx, local = sub
        dirs = local @ _camera_rotation(pose_world.yaw_rad, math.radians(camera.pitch_deg)).T
        eye = np.array([pose_world.x_m, pose_world.y_m, camera.height_m], dtype=np.float32)
        hits = self.cast(np.broadcast_to(eye, dirs.shape), dirs)
        out = np.full(h * w, np.nan, dtype=np.float32)
        out[idx] = np.where(hits.hit, hits.distance_m * local[:, 0], 0.0)
        return out.reshape(h, w)

    def render_look(
        self,
        eye: np.ndarray,
        yaw_rad: float,
        pitch_rad: float,
        width_px: int,
        height_px: int,
        hfov_deg: float,
        hide_object: int | None = None,
    ) -> View:
        """A free camera at ``eye`` [m] (world, z-up) with the given yaw and pitch.

        ``hide_object`` renders the scene as if that object were not there (the control
        that tells whether an image is recognised by its object or by its surroundings).
        """
        origins, dirs = self.look_rays(eye, yaw_rad, pitch_rad, width_px, height_px, hfov_deg)
        hits = (
            self.cast(origins, dirs)
            if hide_object is None
            else self.cast_past(origins, dirs, hide_object)
        )
        rgb = self.shade(hits, dirs).reshape(height_px, width_px, 3)
        # z-depth: the ray length times the cosine to the optical axis (the local x).
        axis_cos = self._local_rays(width_px, height_px, hfov_deg)[:, 0]
        z = np.where(hits.hit, hits.distance_m * axis_cos, 0.0).astype(np.float32)
        obj = np.where(hits.hit, self.face_object[np.maximum(hits.face, 0)], -1)
        return View(
            rgb=rgb,
            depth_m=z.reshape(height_px, width_px),
            object_id=obj.astype(np.int32).reshape(height_px, width_px),
        )


def _camera_rotation(yaw_rad: float, pitch_rad: float) -> np.ndarray:
    """float32 rotation camera frame (x forward, y left, z up) → world: pitched about y,
    then yawed about z."""
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    rot_pitch = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    rot_yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return (rot_yaw @ rot_pitch).astype(np.float32)


def topdown(renderer: Renderer, grid: GridSpec, eye_z_m: float) -> np.ndarray:
    """An orthographic bird's-eye RGB image ``(rows, cols, 3)`` of ``grid``, row 0 = lowest y,
    cast straight down from ``eye_z_m`` (below the ceiling)."""
    gx, gy = grid.cell_centres()
    origins = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, eye_z_m)], axis=1)
    dirs = np.tile(np.array([0.0, 0.0, -1.0], dtype=np.float32), (gx.size, 1))
    hits = renderer.cast(origins, dirs)
    return renderer.shade(hits, dirs).reshape(grid.rows, grid.cols, 3)


def pinhole_directions(width_px: int, height_px: int, hfov_deg: float) -> np.ndarray:
    """Unit ray directions ``(H*W, 3)`` in the camera frame (x forward, y left, z up),
    row-major from the top-left pixel, through pixel centres."""
    if width_px <= 0 or height_px <= 0 or not (0 < hfov_deg < 180):
        raise ValueError(
            f"camera needs positive size and 0 < hfov < 180, got {width_px}x{height_px}, {hfov_deg}"
        )
    f = 0.5 * width_px / math.tan(math.radians(hfov_deg) / 2.0)
    cols = np.arange(width_px) + 0.5 - 0.5 * width_px
    rows = np.arange(height_px) + 0.5 - 0.5 * height_px
    cc, rr = np.meshgrid(cols, rows)
    d = np.stack([np.full_like(cc, f), -cc, -rr], axis=-1).reshape(-1, 3)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d.astype(np.float32)
