"""``connav bench``'s machine reference: a fixed workload, its parts named in the note."""

from __future__ import annotations

import re

from connav.eval.bench import format_table, machine_reference


def test_machine_reference_times_each_part() -> None:
    r = machine_reference(3, ", at the start")
    assert r.name == "machine reference, at the start"
    assert r.repeats == 3
    assert 0 < r.min_ms <= r.median_ms <= r.max_ms
    parts = dict(re.findall(r"([a-z][a-z 0-9]*?) (\d+\.\d+)", r.note.removeprefix("medians ms: ")))
    assert set(parts) == {"loop", "numpy", "matvec", "gemm 2 threads"}
    assert all(float(v) > 0 for v in parts.values())
    # The row's median is of whole repeats, each the sum of the four parts: above any one.
    assert r.max_ms >= max(float(v) for v in parts.values())
    assert "machine reference, at the start" in format_table([r])
