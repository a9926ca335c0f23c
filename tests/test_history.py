"""History folders: round trip, and every broken folder refused naming the file and row."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from connav.config import CameraConfig
from connav.data.history import HistoryError, action_between, load_history, write_history
from connav.geometry import SE2

CAM = CameraConfig(width_px=16, height_px=12)


def _write(tmp_path: Path, n: int = 4) -> Path:
    rng = np.random.default_rng(0)
    poses = np.array([[0.25 * i, 0.0, 0.0] for i in range(n - 1)] + [[0.5, 0.0, math.pi / 4]])
    rgb = rng.integers(0, 256, size=(n, 12, 16, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 9.0, size=(n, 12, 16)).astype(np.float32)
    return write_history(tmp_path / "h", poses, rgb, depth, CAM)


def test_round_trip(tmp_path: Path) -> None:
    out = _write(tmp_path)
    h = load_history(out)
    assert len(h) == 4 and h.camera == CAM
    np.testing.assert_allclose(h.poses[:, :2], [[0, 0], [0.25, 0], [0.5, 0], [0.5, 0]], atol=1e-4)
    assert h.actions == ["", "move_forward", "move_forward", "turn_left"]
    assert h.rgb.shape == (4, 12, 16, 3) and h.rgb.dtype == np.uint8
    assert h.depth_m is not None
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, size=(4, 12, 16, 3), dtype=np.uint8)
    depth = rng.uniform(0.2, 9.0, size=(4, 12, 16)).astype(np.float32)
    np.testing.assert_array_equal(h.rgb, rgb)  # PNG is lossless
    assert np.abs(h.depth_m - depth).max() <= 0.0005 + 1e-6  # millimetres


def test_actions_by_hand() -> None:
    a = SE2(1.0, 1.0, math.pi / 2)
    assert action_between(a, a @ SE2(0.25, 0, 0)) == "move_forward"
    assert action_between(a, a @ SE2(0, -0.25, 0)) == "move_right"
    assert action_between(a, a @ SE2(0, 0, -math.pi / 4)) == "turn_right"


def test_an_existing_folder_is_not_overwritten(tmp_path: Path) -> None:
    out = _write(tmp_path)
    before = sorted(p.name for p in out.rglob("*"))
    with pytest.raises(HistoryError, match="exists already"):
        _write(tmp_path)
    assert sorted(p.name for p in out.rglob("*")) == before
    assert [p.name for p in tmp_path.iterdir()] == ["h"]  # no temporary folder left


def _edit_table(folder: Path, row: int, **changes: str) -> None:
    table = folder / "history.csv"
    rows = list(csv.DictReader(table.open()))
    rows[row].update(changes)
    with table.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


@pytest.mark.parametrize(
    ("row", "changes", "message"),
    [
        (2, {"image": "images/missing.png"}, r"row 4: image 'images/missing.png' not found"),
        (1, {"x": "nan"}, r"row 3: t, x, y, yaw must be finite"),
        (1, {"yaw": "north"}, r"row 3: t, x, y, yaw must be numbers"),
        (2, {"t": "0.5"}, r"row 4: times must increase"),
        (3, {"action": "jump"}, r"row 5: unknown action 'jump'"),
        (0, {"depth": "depth/none.png"}, r"row 2: depth image 'depth/none.png' not found"),
    ],
)
def test_broken_tables_name_file_and_row(
    tmp_path: Path, row: int, changes: dict[str, str], message: str
) -> None:
    out = _write(tmp_path)
    _edit_table(out, row, **changes)
    with pytest.raises(HistoryError, match=message) as err:
        load_history(out)
    assert "history.csv" in str(err.value)


def test_broken_files(tmp_path: Path) -> None:
    out = _write(tmp_path)
    (out / "camera.json").write_text("{")
    with pytest.raises(HistoryError, match=r"camera\.json: not valid JSON"):
        load_history(out)
    out2 = write_history(
        tmp_path / "h2", np.zeros((1, 3)), np.zeros((1, 12, 16, 3), np.uint8), None, CAM
    )
    (out2 / "images" / "000000.png").write_bytes(b"not a png")
    h = load_history(out2)
    with pytest.raises(HistoryError, match="not a readable image"):
        _ = h.rgb
    with pytest.raises(HistoryError, match="does not exist"):
        load_history(tmp_path / "nope")
    (out2 / "history.csv").write_text("t,x,y\n0,0,0\n")
    with pytest.raises(HistoryError, match="missing column"):
        load_history(out2)


def test_times_and_actions_can_be_given(tmp_path: Path) -> None:
    poses = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.3, 0.0, 0.0]])
    rgb = np.zeros((3, 12, 16, 3), np.uint8)
    out = write_history(
        tmp_path / "h", poses, rgb, None, CAM, times_s=np.array([0.0, 0.034, 0.067]),
        actions=["", "move_forward", ""],
    )  # fmt: skip
    h = load_history(out)
    np.testing.assert_allclose(h.times_s, [0.0, 0.034, 0.067])
    assert h.actions == ["", "move_forward", ""]
    for times, actions, message in (
        (np.array([0.0, 0.0004, 1.0]), None, "increase by >= 1 ms"),
        (np.array([0.0, 1.0]), None, "3 times"),
        (None, ["", "fly", ""], "actions"),
    ):
        with pytest.raises(HistoryError, match=message):
            write_history(tmp_path / "x", poses, rgb, None, CAM, times_s=times, actions=actions)
        assert not (tmp_path / "x").exists()
