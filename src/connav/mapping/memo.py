"""What a map update computed from one depth image at one pose, kept for images that come back.

In a sweep, the episodes of one group (a target, a scenario, a seed) start at the same pose
and retrace each other's first moves; the simulator's render cache
(:class:`connav.world.sim.RenderCache`) then hands every such episode the *same* read-only
depth array for the same pose. The obstacle map's and the detector coverage's update of that
image, the cells it touches and how, is then the same too: :class:`DepthMemo` keeps it, so a
student applies it without computing it again. Exact: a hit returns what the same inputs
computed.

Keyed by the consumer's settings (``kind``: the grid, camera and config it computes with), the
array's identity and the pose bit for bit. An entry holds its array, so the identity cannot be
reused by another array while the entry lives. Only arrays flagged read-only are kept, and
they are trusted not to change (the render cache's are never written); a writeable one could
change its pixels under the same identity, so its update is always computed. At most
``max_entries``, the least recently used dropped.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, TypeVar

import numpy as np

from connav.geometry import SE2

T = TypeVar("T")


class DepthMemo:
    """Results of updates by (``kind``, depth array, pose); see the module docstring."""

    def __init__(self, max_entries: int = 3000) -> None:
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self.max_entries = max_entries
        self._entries: OrderedDict[tuple[Any, ...], tuple[np.ndarray, Any]] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, kind: Hashable, depth_m: np.ndarray, pose: SE2, make: Callable[[], T]) -> T:
        """``make()``, or what it returned for the same ``kind``, array and pose. The result is
        shared: ``make`` must return arrays its callers only read."""
        if not isinstance(depth_m, np.ndarray) or depth_m.flags.writeable:
            return make()
        key = (kind, id(depth_m), pose.as_tuple())
        got = self._entries.get(key)
        if got is not None and got[0] is depth_m:
            self._entries.move_to_end(key)
            self.hits += 1
            value: T = got[1]
            return value
        self.misses += 1
        value = make()
        self._entries[key] = (depth_m, value)
        if len(self._entries) > self.max_entries:
            self._entries.popitem(last=False)
        return value

    def clear(self) -> None:
        self._entries.clear()

    def __len__(self) -> int:
        return len(self._entries)
