"""Keep freed memory mapped (glibc only): fewer page faults for repeated large arrays.

glibc's ``malloc`` serves a block above its mmap threshold (128 KB at first, raised
dynamically to at most 32 MB) with a fresh ``mmap`` and gives it back to the kernel on
``free``, and trims the heap's free top above its trim threshold. A CNN forward pass
allocates and frees the same large activations again and again (``perf record -e
page-faults``: torch's fill kernel and oneDNN's convolutions took three quarters of the
faults), so each time the kernel maps and zeroes them anew, page by page: 5,700 page faults per 224 px view at
batch 32 (EfficientNet-Lite0 on one thread; 2,500 at batch 8), ~29 million in the paper
sweep (85 s of system time against 968 s of user time). With the thresholds raised, freed
blocks stay in the process and are reused: 0 faults per view at batch 8, 33 -> 20 ms per
view. Results do not change (where memory comes from is not what is computed); the process
keeps up to ``trim_threshold_bytes`` of freed memory.

:func:`keep_freed_memory` is called by the ``connav`` command and by each sweep worker.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys

# mallopt(3) parameters.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD_BYTES = 64 << 20  # above a batch of 8 views' largest activation at 224 px
TRIM_THRESHOLD_BYTES = 1 << 30


def keep_freed_memory(
    mmap_threshold_bytes: int = MMAP_THRESHOLD_BYTES,
    trim_threshold_bytes: int = TRIM_THRESHOLD_BYTES,
) -> bool:
    """Raise glibc's mmap and trim thresholds for this process (see the module docstring).
    True when both were set; False where the C library is not glibc (macOS, musl, Windows:
    nothing changes) or glibc refuses the mmap threshold (then the trim threshold is not set).
    Process-wide and lasting: call it once, at start-up."""
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c") or "libc.so.6"
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    if mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold_bytes)) != 1:
        return False
    return mallopt(_M_TRIM_THRESHOLD, int(trim_threshold_bytes)) == 1
