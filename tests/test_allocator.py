"""connav.allocator: freed large blocks stay mapped, so reusing them costs no page faults."""

from __future__ import annotations

import resource
import subprocess
import sys

import pytest

from connav.allocator import keep_freed_memory

# A forward pass's pattern: a dozen arrays of 1-6 MB allocated, touched and freed, four times;
# prints the page faults of each round.
_ROUNDS = """
import resource, sys
import numpy as np
if sys.argv[1] == "keep":
    from connav.allocator import keep_freed_memory
    assert keep_freed_memory()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
sizes = [(k % 6 + 1) << 20 for k in range(12)]
for _ in range(4):
    before = faults()
    live = [np.ones(s, dtype=np.uint8) for s in sizes]
    del live
    print(faults() - before)
"""


def _round_faults(mode: str) -> list[int]:
    out = subprocess.run(
        [sys.executable, "-c", _ROUNDS, mode], capture_output=True, text=True, check=True
    )
    return [int(x) for x in out.stdout.split()]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_blocks_are_reused_without_page_faults() -> None:
    pages = sum((k % 6 + 1) << 20 for k in range(12)) // resource.getpagesize()  # 10,752
    plain, kept = _round_faults("plain"), _round_faults("keep")
    # The first round faults its pages in either way; after it, glibc's defaults give the
    # memory back and fault it in again (measured here: ~5,400 a round), the kept settings
    # reuse it (0).
    assert min(plain[1:]) > pages // 4, plain
    assert max(kept[1:]) < pages // 100, kept


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_setting_twice_is_harmless() -> None:
    assert keep_freed_memory() is True
    assert keep_freed_memory() is True


def test_elsewhere_than_linux_nothing_is_changed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "platform", "darwin")
    assert keep_freed_memory() is False
