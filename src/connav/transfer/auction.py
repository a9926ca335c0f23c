"""Choosing a teacher among several: an auction on cheap bids.

The paper's Applications section: "a teacher equipped with object maps that include the
student's view image and the target images" wins. Each teacher's proxy answers a ``bid``
(``docs/protocol.md``): how strongly its history matches the target (its map's best cell
``peak``, how peaked the map is ``mass_near``, how many cells reach even odds ``cells``) and
whether it recognises the student's view (``place``: its localiser's best score, None when
it does not). The bids are asked of every teacher at once, each on its own thread, and the
auction closes at ``deadline_s``: a teacher that has not answered by then loses (its thread
is left to end with its transport's own timeout; the auction does not wait for it).

**The rule** (:func:`rank_bids`): only a teacher that has seen the target (``cells`` ≥ 1)
can win. Among those, one that recognises the student's view ranks before one that does not
(without a localisation its map cannot be placed on the student's); then the higher
``peak``, then the higher ``mass_near`` (one clear blob before a map spread over the house),
then the higher ``place``, then the lower index (the order the teachers were given). No
teacher with ``cells`` ≥ 1: no winner, and the student goes on alone, having paid only the
bids.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from connav.transfer.images import ImageEncoding
from connav.transfer.messages import BidReply
from connav.transfer.transport import TeacherClient

DEFAULT_DEADLINE_S = 2.0  # the auction closes this long after the bids were asked


@dataclass(frozen=True)
class AuctionResult:
    """``bids``: each teacher's bid in the order given (None: no bid by the deadline, or
    refused); ``ranking``: the teachers that may win, best first (:func:`rank_bids`);
    ``winner``: the first of them, None when no teacher has seen the target."""

    bids: tuple[BidReply | None, ...]
    ranking: tuple[int, ...]

    @property
    def winner(self) -> int | None:
        return self.ranking[0] if self.ranking else None


def rank_bids(bids: Sequence[BidReply | None]) -> tuple[int, ...]:
    """The indices of the bids that may win, best first (the module's rule)."""

    def key(i: int) -> tuple[float, ...]:
        b = bids[i]
        assert b is not None
        place = -math.inf if b.place is None else b.place
        return (b.place is None, -b.peak, -b.mass_near, -place, i)

    able = [i for i, b in enumerate(bids) if b is not None and b.cells >= 1]
    return tuple(sorted(able, key=key))


def run_auction(
    teachers: Sequence[TeacherClient],
    target_code: np.ndarray,
    view_rgb: np.ndarray | None = None,
    encoding: ImageEncoding | None = None,
    deadline_s: float = DEFAULT_DEADLINE_S,
) -> AuctionResult:
    """Ask every teacher's bid for ``target_code`` (with the student's current view
    ``view_rgb``, sent in ``encoding``) at once and rank the bids in by ``deadline_s``."""
    if not (math.isfinite(deadline_s) and deadline_s > 0):
        raise ValueError(f"the auction's deadline must be > 0 s, got {deadline_s}")
    bids: list[BidReply | None] = [None] * len(teachers)
    lock = threading.Lock()
    closed = False

    def ask(i: int, client: TeacherClient) -> None:
        bid = client.bid(target_code, view_rgb, encoding)
        with lock:
            if not closed:  # a bid after the close is not counted
                bids[i] = bid

    threads = [
        threading.Thread(target=ask, args=(i, c), name=f"connav-bid-{i}", daemon=True)
        for i, c in enumerate(teachers)
    ]
    for t in threads:
        t.start()
    close_at = time.monotonic() + deadline_s
    for t in threads:
        t.join(max(close_at - time.monotonic(), 0.0))
    with lock:
        closed = True
        final = tuple(bids)
    return AuctionResult(final, rank_bids(final))
