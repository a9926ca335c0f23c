"""Writing files so that a failure leaves nothing half-written."""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path

import numpy as np


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_many(files: dict[Path, bytes]) -> None:
    """Write all ``files`` or none of them.

    Each file goes to a temporary sibling first; then they are renamed into place. If a rename
    fails, the earlier ones are undone: the files they replaced come back.
    """
    temps: list[tuple[str, Path]] = []
    done: list[tuple[Path, str | None]] = []  # renamed into place, with the file it replaced
    try:
        for path, data in files.items():
            fd, tmp = tempfile.mkstemp(prefix="." + path.name, dir=path.parent)
            temps.append((tmp, path))
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give what open() would
        for tmp, path in temps:
            backup = None
            if path.is_file():
                fd, backup = tempfile.mkstemp(prefix="." + path.name + ".old", dir=path.parent)
                os.close(fd)
                os.replace(path, backup)
            try:
                os.replace(tmp, path)
            except BaseException:
                if backup is not None:
                    os.replace(backup, path)
                raise
            done.append((path, backup))
    except BaseException:
        for path, backup in reversed(done):
            if backup is None:
                path.unlink()
            else:
                os.replace(backup, path)
        raise
    finally:
        for tmp, _ in temps:
            if os.path.exists(tmp):
                os.unlink(tmp)
    for _, backup in done:
        if backup is not None:
            os.unlink(backup)


def png_bytes(image: np.ndarray) -> bytes:
    """PNG encoding of an ``(H, W, 3)`` uint8 or ``(H, W)`` uint8/uint16 image."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write an image atomically, creating its folder."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_many({p: png_bytes(image)})
