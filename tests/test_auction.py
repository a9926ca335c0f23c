"""The auction among several teachers: the rule on hand-made bids, a silent teacher losing
without stalling, and real proxies bidding through the in-process transport."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from conftest import tiny_proxy
from connav.transfer.auction import rank_bids, run_auction
from connav.transfer.messages import BidReply, ErrorReply, decode, encode
from connav.transfer.transport import InProcessTransport, TeacherClient


def bid(peak: float, mass: float, cells: int, place: float | None) -> BidReply:
    return BidReply(0, peak, mass, cells, place)


def test_the_rule_by_hand() -> None:
    bids = [
        bid(0.99, 0.9, 40, None),  # 0: a strong map, but it does not know the view
        bid(0.80, 0.5, 30, 0.4),  # 1: knows the view
        None,  # 2: no bid
        bid(0.80, 0.7, 12, 0.2),  # 3: as peaked as 1 is high, more peaked: before 1
        bid(0.0, 0.0, 0, 0.9),  # 4: has not seen the target: cannot win
        bid(0.95, 0.2, 50, 0.1),  # 5: knows the view, the highest peak of those that do
    ]
    assert rank_bids(bids) == (5, 3, 1, 0)
    assert rank_bids([None, bid(0.0, 0.0, 0, None)]) == ()
    # Ties to the last: the earlier teacher.
    assert rank_bids([bid(0.7, 0.5, 3, 0.3), bid(0.7, 0.5, 3, 0.3)]) == (0, 1)


class FixedTransport:
    """Answers every request with ``reply`` (a message whose id is replaced by the
    request's; None: no reply) after ``delay_s`` (cut short by :attr:`release`); counts
    bytes."""

    def __init__(self, reply: BidReply | ErrorReply | None, delay_s: float = 0.0) -> None:
        self.reply = reply
        self.delay_s = delay_s
        self.bytes_up = 0
        self.bytes_down = 0
        self.release = threading.Event()

    def request(self, data: bytes) -> bytes | None:
        self.bytes_up += len(data)
        if self.delay_s:
            self.release.wait(self.delay_s)
        if self.reply is None:
            return None
        out = encode(dataclasses.replace(self.reply, request_id=decode(data).request_id))
        self.bytes_down += len(out)
        return out


def test_a_silent_teacher_loses_without_stalling_the_auction() -> None:
    code = np.ones(8, np.float32)
    good = BidReply(0, 0.9, 0.8, 10, 0.5)
    better = BidReply(0, 0.95, 0.8, 10, 0.5)
    silent = FixedTransport(better, delay_s=30.0)  # would win, but answers too late
    teachers = [
        TeacherClient(FixedTransport(good)),
        TeacherClient(silent),
        TeacherClient(FixedTransport(None)),  # gone: no reply
        TeacherClient(FixedTransport(ErrorReply(0, "no"))),  # refuses
    ]
    t0 = time.monotonic()
    result = run_auction(teachers, code, deadline_s=0.3)
    took = time.monotonic() - t0
    silent.release.set()  # let its thread end
    assert took < 2.0  # the deadline, not the silent teacher's 30 s
    assert result.winner == 0 and result.ranking == (0,)
    assert result.bids[1] is None and result.bids[2] is None and result.bids[3] is None
    assert teachers[0].transport.bytes_up > 0  # the bid's bytes are counted
    assert teachers[3].errors  # the refusal is recorded
    with pytest.raises(ValueError, match="deadline"):
        run_auction(teachers, code, deadline_s=0.0)


def test_real_proxies_bid_and_the_one_that_saw_the_target_wins(tiny) -> None:  # type: ignore[no-untyped-def]
    """Two teachers over the same tiny history, one of them answering for a history that is
    elsewhere (its localiser knows no view): the one that recognises the view wins."""
    here = tiny_proxy(tiny)
    elsewhere = tiny_proxy(tiny)
    elsewhere.localizer.true_view_in_teacher = lambda _img: None  # never there: novel
    code = here.matcher.target_code(here.history.rgb[3:4])[0]
    view = here.history.rgb[1]
    clients = [TeacherClient(InProcessTransport(p)) for p in (elsewhere, here)]
    result = run_auction(clients, code, view)
    a, b = result.bids
    assert a is not None and b is not None
    assert a.place is None and b.place is not None
    assert a.peak == b.peak and a.cells == b.cells > 0  # the same history: the same map
    assert result.winner == 1 and result.ranking == (1, 0)


def test_several_teachers_in_an_episode(house) -> None:  # type: ignore[no-untyped-def]
    """``TransferConfig(teachers=3)``: the episode's own teacher and two of other targets
    (same scenario and seed, shuffled); the auction's choice and the bids' bytes in the
    record; the same record twice; one teacher keeps the columns of before."""
    from connav.agent import AgentConfig
    from connav.errors import ConnavError
    from connav.eval.episode import EpisodeRunner, TransferConfig

    runner = EpisodeRunner(house.scene, house.config)
    target = house.scene.targets[2].id
    ep = runner.episode(target, "start_goal", 0)
    eps, own = runner.teacher_episodes(ep, 3)
    assert eps[own] is ep and len({e.target_id for e in eps}) == 3
    assert {(e.scenario, e.seed) for e in eps} == {("start_goal", 0)}
    again, own2 = runner.teacher_episodes(ep, 3)
    assert [e.target_id for e in again] == [e.target_id for e in eps] and own2 == own
    agent = AgentConfig(max_steps=30)
    one = runner.run(
        target, "start_goal", "proposed", 0, agent=agent, transfer=TransferConfig()
    ).record()
    assert "teachers" not in one
    records = []
    for choice in ("auction", "auction", "random", "random"):
        tcfg = TransferConfig(teachers=3, choice=choice)
        r = runner.run(target, "start_goal", "proposed", 0, agent=agent, transfer=tcfg).record()
        r.pop("wall_s")
        records.append(r)
        assert r["teachers"] == 3 and r["teacher_choice"] == choice
        assert r["chosen_own"] in (True, False, None)
        assert r["bytes_up"] > 0
    assert records[0] == records[1] and records[2] == records[3]
    # The auction's bids are paid on top of what the chosen teacher is asked.
    if records[0]["chosen_own"]:
        assert records[0]["bytes_up"] > one["bytes_up"]
    with pytest.raises(ConnavError, match=r"teachers must be in 1\.\.16"):
        TransferConfig(teachers=0)
    with pytest.raises(ConnavError, match="unknown teacher choice 'best'"):
        TransferConfig(choice="best")


def test_forget_teachers_keeps_the_proxies_used_last(house) -> None:  # type: ignore[no-untyped-def]
    """Least recently used out first; a proxy asked for again counts as used (stand-ins in
    the cache, so that nothing is rendered)."""
    from connav.eval.episode import EpisodeRunner, TransferConfig
    from connav.perception.cellhead import DEFAULT_HEAD

    runner = EpisodeRunner(house.scene, house.config)
    tcfg = TransferConfig()
    eps = [runner.episode(o.id, "start", 0) for o in house.scene.targets[:3]]
    stand_ins = [object() for _ in eps]
    for e, p in zip(eps, stand_ins, strict=True):
        key = (e.target_id, e.scenario, e.seed, tcfg.teacher_camera_px, DEFAULT_HEAD)
        runner._proxies[key] = p  # type: ignore[assignment]
    assert runner.proxy(eps[0], tcfg) is stand_ins[0]  # used again: now the most recent
    runner.forget_teachers(keep=2)
    assert list(runner._proxies.values()) == [stand_ins[2], stand_ins[0]]
    assert runner._episodes  # kept with the proxies
    runner.forget_teachers()
    assert not runner._proxies and not runner._episodes


def test_the_auction_table_by_hand() -> None:
    from connav.errors import ConnavError
    from connav.eval.auction_eval import auction_markdown, auction_table

    def row(target: int, spl: float, own: bool | None = None, up: int = 1000) -> dict:
        r = {
            "scenario": "start",
            "target_id": target,
            "seed": 0,
            "spl": spl,
            "success": spl > 0,
            "bytes_up": up,
            "bytes_down": 100,
        }
        if own is not None or up == 2000:
            r["chosen_own"] = own
        return r

    rows = {
        "auction": [row(1, 0.5, True, 2000), row(2, 0.2, False, 2000), row(3, 0.9, None, 2000)],
        "random": [row(1, 0.1, False, 2000), row(2, 0.2, True, 2000), row(3, 0.3, False, 2000)],
        "oracle": [row(1, 0.5), row(2, 0.8), row(3, 0.9), row(4, 1.0)],  # 4: not in all
    }
    t = {x["condition"]: x for x in auction_table(rows)}
    a = t["auction"]
    assert a["episodes"] == 3 and a["spl"] == pytest.approx(1.6 / 3)
    assert a["spl_minus_oracle"] == pytest.approx((0.0 - 0.6 + 0.0) / 3)
    assert a["auction_minus_random"][0] == pytest.approx((0.4 + 0.0 + 0.6) / 3)
    assert a["own_teacher"] == pytest.approx(1 / 3) and a["no_teacher"] == pytest.approx(1 / 3)
    assert a["kb_up"] == pytest.approx(2.0) and t["oracle"]["own_teacher"] is None
    assert t["random"]["auction_minus_random"] is None
    lo, hi = a["spl_ci"]
    assert lo <= a["spl"] <= hi
    assert "| start | auction | 3 |" in auction_markdown(list(t.values()))
    with pytest.raises(ConnavError, match="oracle"):
        auction_table({"auction": rows["auction"]})
    with pytest.raises(ConnavError, match="unknown conditions"):
        auction_table({**rows, "best": []})
