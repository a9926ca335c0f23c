"""Place classes and the synthetic localiser (P^E)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from connav.errors import ConnavError
from connav.geometry import SE2
from connav.transfer.localizers import PlaceClasses, SyntheticLocalizer


def _trajectory() -> np.ndarray:
    """A 10 m straight drive east (yaw 0) then 5 m north (yaw π/2), a view every 0.25 m."""
    east = np.column_stack([np.arange(0, 10, 0.25), np.full(40, 0.5), np.zeros(40)])
    north = np.column_stack(
        [np.full(20, 10.2), np.arange(0.5, 5.5, 0.25), np.full(20, math.pi / 2)]
    )
    return np.concatenate([east, north])


def test_place_classes_by_hand() -> None:
    places = PlaceClasses(_trajectory())
    # 10 cells × heading 0 along the drive east, 6 (y 0.5 … 5.25) × heading bin 2 going north.
    assert len(places) == 16
    k = places.class_of(SE2(3.6, 0.2, 0.1))
    assert k is not None
    assert places.keys[k].tolist() == [3, 0, 0]
    np.testing.assert_allclose(places.poses[k], [3.375, 0.5, 0.0])  # mean of 3.0..3.75
    assert places.class_of(SE2(3.6, 0.2, math.pi)) is None  # never faced west there
    assert places.class_of(SE2(-4.0, 0.2, 0.0)) is None


def test_neighbours_come_nearest_first() -> None:
    places = PlaceClasses(_trajectory())
    k = places.class_of(SE2(5.5, 0.5, 0.0))
    assert k is not None
    order = places.neighbours(k)
    assert order[0] == k
    xs = sorted(places.keys[order[1:3], 0].tolist())
    assert xs == [4, 6]


@pytest.mark.parametrize("p_error", [0.0, 0.2, 0.5, 1.0])
def test_failure_rate_matches_p_error(p_error: float) -> None:
    traj = _trajectory()
    places = PlaceClasses(traj)
    rng = np.random.default_rng(3)
    truth_rng = np.random.default_rng(4)
    current = {"pose": SE2()}
    loc = SyntheticLocalizer(places, p_error, lambda _img: current["pose"], rng)
    n, fails = 4000, 0
    for _ in range(n):
        p = traj[int(truth_rng.integers(len(traj)))]
        current["pose"] = SE2(*p)
        res = loc.localize()
        assert not res.novel and len(res.hypotheses) == 5
        top = places.class_of(res.hypotheses[0].pose)
        fails += top != places.class_of(current["pose"])
        assert math.isclose(sum(h.score for h in res.hypotheses), 1.0)
    rate = fails / n
    sigma = math.sqrt(max(p_error * (1 - p_error), 1e-12) / n)
    assert abs(rate - p_error) <= 4 * sigma + 1e-12, rate


def test_unvisited_places_are_novel_and_bad_p_error_refused() -> None:
    places = PlaceClasses(_trajectory())
    loc = SyntheticLocalizer(
        places, 0.0, lambda _img: SE2(20.0, 20.0, 0.0), np.random.default_rng(0)
    )
    assert loc.localize().novel
    with pytest.raises(ConnavError, match=r"P\^E must be in \[0, 1\]"):
        SyntheticLocalizer(places, 1.5, lambda _img: SE2(), np.random.default_rng(0))


def test_a_view_next_to_a_teacher_view_is_not_novel_across_a_cell_border() -> None:
    places = PlaceClasses(_trajectory())
    # The drive north runs at x = 10.2 (cell 10). A view at x = 9.95 lies in cell 9, which the
    # teacher never saw heading north, but 0.25 m from its view at (10.2, 2.0).
    beside = SE2(9.95, 2.0, math.pi / 2)
    assert places.class_of(beside) is None
    k = places.place_of(beside)
    assert k is not None and places.keys[k].tolist() == [10, 2, 2]
    assert places.place_of(SE2(9.6, 2.0, math.pi / 2)) is None  # 0.6 m: beyond half a cell
    assert places.place_of(SE2(9.95, 2.0, math.pi / 2 + 0.5)) is None  # 29° off: beyond half a bin


def test_anchor_view_gives_a_right_answer_the_true_pose() -> None:
    traj = _trajectory()
    places = PlaceClasses(traj)
    truth = SE2(*traj[7]) @ SE2(0.1, -0.05, 0.2)  # near a teacher view, off its class pose
    k = places.place_of(truth)
    assert k is not None
    view = SyntheticLocalizer(places, 0.0, lambda _img: truth, np.random.default_rng(0))
    res = view.localize()
    assert res.hypotheses[0].pose == truth
    assert [h.pose for h in res.hypotheses[1:]] == [
        SE2(*places.poses[j]) for j in places.neighbours(k)[1:5]
    ]
    cls = SyntheticLocalizer(
        places, 0.0, lambda _img: truth, np.random.default_rng(0), anchor="class"
    )
    assert cls.localize().hypotheses[0].pose == SE2(*places.poses[k])
    # A wrong answer (P^E = 1) is a class pose, never the truth.
    wrong = SyntheticLocalizer(places, 1.0, lambda _img: truth, np.random.default_rng(0))
    top = wrong.localize().hypotheses[0].pose
    assert top != truth and places.class_of(top) != k
    with pytest.raises(ConnavError, match="unknown anchor"):
        SyntheticLocalizer(places, 0.0, lambda _img: truth, np.random.default_rng(0), anchor="x")


# ------------------------------------------------- the same answers at another P^E
def test_same_answers_by_hand() -> None:
    """An answer fails iff its draw is below P^E: draws 0.1 and 0.7 fail at P^E 0.2 only the
    first, at 0.6 still the first, at 0.8 both."""
    from connav.eval.episode import same_answers

    draws = [0.1, 0.7]
    assert same_answers(draws, 0.2, 0.6) and same_answers(draws, 0.6, 0.2)
    assert not same_answers(draws, 0.6, 0.8)  # 0.7 fails at 0.8, not at 0.6
    assert not same_answers(draws, 0.0, 0.2)  # 0.1 fails at 0.2, not at 0
    assert same_answers([0.2], 0.0, 0.2)  # 0.2 < 0.2 is False: it fails at neither
    assert same_answers([], 0.0, 1.0)  # no answer drew anything: the same episode


@given(
    st.lists(st.floats(0.0, 1.0, exclude_max=True), max_size=8),
    st.floats(0.0, 1.0),
    st.floats(0.0, 1.0),
)
def test_same_answers_is_the_same_fail_pattern(draws: list[float], a: float, b: float) -> None:
    from connav.eval.episode import same_answers

    assert same_answers(draws, a, b) == ([u < a for u in draws] == [u < b for u in draws])


def test_the_draws_say_which_answers_failed() -> None:
    """The localiser keeps each answer's uniform draw, and an answer's top class is wrong iff
    its draw is below P^E; a novel answer draws nothing."""
    traj = _trajectory()
    places = PlaceClasses(traj)
    current: dict[str, SE2 | None] = {"pose": None}
    loc = SyntheticLocalizer(places, 0.5, lambda _img: current["pose"], np.random.default_rng(5))
    assert loc.localize().novel and loc.draws == []
    for p in traj[::3]:
        current["pose"] = SE2(*p)
        top = places.class_of(loc.localize().hypotheses[0].pose)
        assert (top != places.class_of(current["pose"])) == (loc.draws[-1] < 0.5)
    assert len(loc.draws) == len(traj[::3])
