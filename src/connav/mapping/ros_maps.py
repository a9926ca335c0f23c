"""Maps out to ROS ``map_server`` (ROS 1 ``map_server``, ROS 2 ``nav2_map_server``): a YAML
of fields and a binary PGM (``P5``), the PGM's first row the grid's top (highest y).

The obstacle map is written trinary (``OccupancyMap.to_ros``). A probability map — the
object map, P(target in cell) — is written in ``scale`` mode so that ``map_server`` reads
the probability back as the cell's occupancy in percent: the pixel is
``v = round(255 (1 - p))`` and ``map_server`` computes ``occ = (255 - v) / 255`` (≈ p, to
1/510) and, with ``free_thresh`` 0 and ``occupied_thresh`` 0.99, the cell value
``99 · occ / 0.99 = 100 · occ`` truncated (100·p to within 1.2), 100 above 0.99. An object map has no unknown
cells: where no view reached, it holds its prior (0.5 → 50).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from connav.geometry import GridSpec

PROBABILITY_FREE_THRESH = 0.0
PROBABILITY_OCCUPIED_THRESH = 0.99


def probability_to_ros(
    prob: np.ndarray, grid: GridSpec, image: str = "map.pgm"
) -> tuple[dict[str, Any], np.ndarray]:
    """``map_server``'s YAML fields and the ``(rows, cols)`` uint8 image of a probability
    grid ``prob`` (``grid.shape``, values in [0, 1]), image row 0 at the top (highest y).
    ``origin`` is the map-frame pose of the lower-left corner of cell ``(0, 0)`` [m]."""
    p = np.asarray(prob, dtype=np.float64)
    if p.shape != grid.shape:
        raise ValueError(f"probabilities {p.shape} do not match the grid {grid.shape}")
    if not np.all(np.isfinite(p)) or (p.size and (p.min() < 0 or p.max() > 1)):
        raise ValueError("probabilities must be finite and in [0, 1]")
    img = np.round(255.0 * (1.0 - p)).astype(np.uint8)
    meta = map_server_fields(
        grid, image, "scale", PROBABILITY_OCCUPIED_THRESH, PROBABILITY_FREE_THRESH
    )
    return meta, top_row_first(img)


def map_server_fields(
    grid: GridSpec, image: str, mode: str, occupied_thresh: float, free_thresh: float
) -> dict[str, Any]:
    """A ``map_server`` YAML's fields for ``grid``: ``origin`` is the map-frame pose of the
    lower-left corner of cell ``(0, 0)`` [m], ``image`` the PGM's name relative to the YAML."""
    return {
        "image": image,
        "resolution": float(grid.resolution_m),
        "origin": [float(grid.origin_x_m), float(grid.origin_y_m), 0.0],
        "negate": 0,
        "occupied_thresh": occupied_thresh,
        "free_thresh": free_thresh,
        "mode": mode,
    }


def top_row_first(img: np.ndarray) -> np.ndarray:
    """A grid image (row 0 the lowest y) as a PGM's rows (row 0 the top)."""
    return np.ascontiguousarray(img[::-1])


def ros_map_files(path_yaml: Path, meta: dict[str, Any], img: np.ndarray) -> dict[Path, bytes]:
    """The bytes of ``path_yaml`` and of its PGM beside it (same stem, named by the YAML's
    ``image``), for :func:`connav.fileio.atomic_write_many`."""
    p = Path(path_yaml)
    pgm = p.with_suffix(".pgm")
    if pgm == p:
        raise ValueError(f"a map_server map needs a YAML path, not the PGM's own name: {p}")
    if meta.get("image") != pgm.name:
        raise ValueError(f"the YAML's image {meta.get('image')!r} is not {pgm.name!r}")
    if img.dtype != np.uint8 or img.ndim != 2:
        raise ValueError(f"a PGM needs a 2-D uint8 image, got {img.dtype} {img.shape}")
    rows, cols = img.shape
    pgm_bytes = f"P5\n{cols} {rows}\n255\n".encode("ascii") + np.ascontiguousarray(img).tobytes()
    text = yaml.safe_dump(meta, sort_keys=False, default_flow_style=None)
    return {p: text.encode("utf-8"), pgm: pgm_bytes}
