"""Method ``proposed`` end to end in process: the teacher's map lands on the target in the
student's frame; a teacher that never answers leaves exactly ``wo_merge``."""

from __future__ import annotations

import numpy as np
import pytest

from connav.agent import AgentConfig
from connav.eval.episode import EpisodeRunner, TransferConfig
from connav.geometry import SE2

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def runner(house):  # type: ignore[no-untyped-def]
    return EpisodeRunner(house.scene, house.config)


def test_the_aligned_teacher_map_lands_on_the_target(runner) -> None:  # type: ignore[no-untyped-def]
    """For the first targets whose teacher map is right (best cell ≤ 0.5 m from the target,
    by ground truth), the oracle's top hypothesis puts that cell within 1.5 m of the target in
    the student's own frame: localisation, the SE2 chain and the resampling agree up to the
    place class's quantisation (its pose is the mean of the teacher's views in a 1 m × 45°
    class: ≤ ~0.5 m and 22.5° off, 1.2 m at 3 m). A wrong chain is metres off."""
    checked = 0
    transfer = TransferConfig(teacher_camera_px=128)  # cheaper; the chain is the same
    for obj in runner.scene.targets[:8]:
        out = runner.run(
            obj.id, "start_goal", "proposed", 0, AgentConfig(max_steps=12), transfer=transfer
        )
        st, ep = out.student, out.episode
        assert st.teacher_map is not None and out.bytes_down > 0
        dense = st.teacher_map.dense()
        rc = np.unravel_index(int(np.argmax(dense)), dense.shape)
        best_teacher = st.teacher_map.grid.cell_to_world(np.array([rc]))[0]
        world = SE2(*ep.teacher_path[0]).apply(best_teacher)
        if np.hypot(*(world - obj.centre[:2])) > 0.5 or not st.teacher_aligned:
            continue
        top = st.teacher_aligned[0]
        rc2 = np.unravel_index(int(np.argmax(top)), top.shape)
        own = st.grid.cell_to_world(np.array([rc2]))[0]
        target_own = ep.student_start.inverse().apply(obj.centre[:2])
        assert np.hypot(*(own - target_own)) <= 1.5, (obj.id, own, target_own)
        checked += 1
    assert checked >= 2


class _DeadTransport:
    bytes_up = 0
    bytes_down = 0

    def request(self, data: bytes) -> None:
        self.bytes_up += len(data)
        return None


def test_a_silent_teacher_leaves_wo_merge(runner, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    import connav.eval.episode as episode_module

    target = runner.scene.targets[1].id
    alone = runner.run(target, "start", "wo_merge", 0, AgentConfig(max_steps=60))
    monkeypatch.setattr(episode_module, "InProcessTransport", lambda _proxy: _DeadTransport())
    silent = runner.run(
        target,
        "start",
        "proposed",
        0,
        AgentConfig(max_steps=60),
        transfer=TransferConfig(teacher_camera_px=128),
    )
    assert silent.trace.positions_world == alone.trace.positions_world
    assert silent.metrics == alone.metrics
    rec = silent.record()
    assert rec["transfer_failed"] is True and rec["bytes_down"] == 0 and rec["bytes_up"] > 0
    assert silent.trace.transfer_errors == ["no reply"]


def test_bad_transfer_config_is_refused() -> None:
    from connav.errors import ConnavError

    with pytest.raises(ConnavError, match=r"p_error \(P\^E\) must be in \[0, 1\]"):
        TransferConfig(p_error=1.5)
    with pytest.raises(ConnavError, match="unknown localizer"):
        TransferConfig(localizer="gps")


class _Recorder:
    """The real in-process transport, keeping each request and each localize request with
    its reply."""

    def __init__(self, proxy) -> None:  # type: ignore[no-untyped-def]
        from connav.transfer.transport import InProcessTransport

        self.inner = InProcessTransport(proxy)
        self.localize: list[tuple[object, object]] = []
        self.requests: list[object] = []

    @property
    def bytes_up(self) -> int:
        return self.inner.bytes_up

    @property
    def bytes_down(self) -> int:
        return self.inner.bytes_down

    def request(self, data: bytes) -> bytes | None:
        from connav.transfer.messages import LocalizeQuery, decode

        reply = self.inner.request(data)
        msg = decode(data)
        self.requests.append(msg)
        if isinstance(msg, LocalizeQuery) and reply is not None:
            self.localize.append((msg, decode(reply)))
        return reply


def test_the_default_student_localises_frugally(runner, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Default ``LocalizeConfig``: views sent as WebP at the camera's size, up to 8 at the
    start and one at a sub-goal, none from where a view was answered ``novel`` already
    (0.5 m, 22.5°), and none after the alignment is confirmed (by the second answer) while the
    robot stays near it; the every-view rule sends more bytes."""
    import dataclasses
    import math

    import connav.eval.episode as episode_module
    from connav.agent import LOCALIZE_EVERY_VIEW, LocalizeConfig
    from connav.transfer.images import decode_image

    recorders: list[_Recorder] = []

    def recording(proxy):  # type: ignore[no-untyped-def]
        recorders.append(_Recorder(proxy))
        return recorders[-1]

    monkeypatch.setattr(episode_module, "InProcessTransport", recording)
    transfer = TransferConfig(teacher_camera_px=128)
    stay = dataclasses.replace(LocalizeConfig(), again_after_m=1000.0)
    aligned = 0
    cam = runner.config.camera
    for obj in runner.scene.targets[:4]:
        out = {}
        for name, loc in (("frugal", stay), ("every", LOCALIZE_EVERY_VIEW)):
            cfg = AgentConfig(method="proposed", max_steps=120, localize=loc)
            out[name] = runner.run(obj.id, "start_goal", "proposed", 0, cfg, transfer=transfer)
            sent = recorders[-1].localize
            if name != "frugal":
                continue
            # At most 8 views of the first look-around and one per reached sub-goal.
            assert len(sent) <= 8 + len(out[name].trace.subgoals_own)
            for msg, _reply in sent:
                image = msg.image  # type: ignore[attr-defined]
                assert image[:4] == b"RIFF" and image[8:12] == b"WEBP"
                assert decode_image(image).shape[:2] == (cam.height_px, cam.width_px)
            answered = [k for k, (_m, r) in enumerate(sent) if r.hypotheses]  # type: ignore[attr-defined]
            if answered:
                # At P^E 0 the second answer confirms the first: nothing asked after it,
                # and at most confirm_tries queries wait for it.
                assert len(answered) <= 2
                assert len(answered) == 1 or answered[1] == len(sent) - 1
                assert len(sent) - 1 - answered[0] <= stay.confirm_tries
                aligned += 1
            novel = out[name].student._novel_poses
            assert len(novel) == out[name].trace.novel_answers
            for k, (x, y, yaw) in enumerate(novel):
                for px, py, pyaw in novel[:k]:
                    turn = abs(math.remainder(yaw - pyaw, 2 * math.pi))
                    assert math.hypot(x - px, y - py) > 0.5 or turn >= math.pi / 8
        assert out["frugal"].bytes_up < out["every"].bytes_up
    assert aligned >= 1  # the rule was exercised, not only novel answers


def test_bad_localize_config_is_refused() -> None:
    from connav.agent import LocalizeConfig
    from connav.errors import ConnavError

    for bad in (
        {"views": 0},
        {"views": True},
        {"again_after_m": -1.0},
        {"again_after_m": float("nan")},
        {"skip_novel_m": -0.5},
        {"subgoal_views": 0},
        {"confirm_within_m": float("inf")},
        {"confirm_tries": 0},
    ):
        with pytest.raises(ConnavError, match="LocalizeConfig"):
            LocalizeConfig(**bad)  # type: ignore[arg-type]


def test_a_reused_p_e_episode_is_the_episode_run_there(house) -> None:  # type: ignore[no-untyped-def]
    """``reuse_p_e``: every record equals a fresh runner's at the same P^E but for wall_s and
    ``same_as_p_e``; P^E 1e-9 repeats P^E 0's episode (no draw lies in [0, 1e-9)), P^E 1
    runs anew (every draw lies below 1)."""
    agent = AgentConfig(max_steps=80)
    target = house.scene.targets[1].id
    pes = (0.0, 1e-9, 0.5, 1.0)
    reusing = EpisodeRunner(house.scene, house.config, reuse_p_e=True)
    fresh = EpisodeRunner(house.scene, house.config)
    for pe in pes:
        t = TransferConfig(p_error=pe, teacher_camera_px=128)
        a = reusing.run(target, "start_goal", "proposed", 0, agent, transfer=t).record()
        b = fresh.run(target, "start_goal", "proposed", 0, agent, transfer=t).record()
        assert a.pop("same_as_p_e", None) is None or pe > 0
        assert "same_as_p_e" not in b
        assert {k: v for k, v in a.items() if k != "wall_s"} == {
            k: v for k, v in b.items() if k != "wall_s"
        }, pe
    runs = reusing._p_e_runs
    assert runs and all(len(draws) > 0 for _, draws, _ in runs)
    tiny = TransferConfig(p_error=1e-9, teacher_camera_px=128)
    again = reusing.run(target, "start_goal", "proposed", 0, agent, transfer=tiny)
    assert again.same_as_p_e == 0.0
    copied = len(pes) - len(runs)
    assert copied >= 1 and [o.p_error for _, _, o in runs][:1] == [0.0]
    assert 1.0 in [o.p_error for _, _, o in runs]  # P^E 1 failed every answer: run anew
    reusing.forget_teachers()
    assert not reusing._p_e_runs


def test_an_alignment_is_merged_at_once_and_confirmed_or_dropped(runner) -> None:  # type: ignore[no-untyped-def]
    """``confirm_within_m``: the first answer is merged; a second that puts the teacher map's
    peak at the same place confirms it, one that does not drops it, and after that only two
    answers in a row that agree are merged; a confirmed alignment outlives one contrary
    answer. Answers are built by hand: ``right`` answers from two view poses imply one
    teacher → student transform, ``wrong`` another (metres and 90° away)."""
    from connav.agent import LocalizeConfig

    loc = LocalizeConfig(confirm_within_m=1.0)
    cfg = AgentConfig(max_steps=4, localize=loc)
    target = runner.scene.targets[0].id
    transfer = TransferConfig(teacher_camera_px=128)
    st = runner.run(target, "start_goal", "proposed", 0, cfg, transfer=transfer).student
    assert st.teacher_map is not None and len(st.teacher_map.values) > 0
    true_tf = SE2(1.5, -0.5, 0.4)  # teacher → student
    wrong_tf = SE2(-4.0, 3.0, 0.4 + np.pi / 2)

    def answer(tf: SE2, view: SE2) -> tuple[tuple[float, float, float, float], ...]:
        h = tf.inverse() @ view  # the view's pose in the teacher's frame
        return ((h.x_m, h.y_m, h.yaw_rad, 1.0),)

    def reset() -> None:
        st.teacher_aligned, st._last_answer = [], None
        st._confirmed = st._doubted = False

    v1, v2, v3 = SE2(0.0, 0.0, 0.0), SE2(0.75, 0.25, np.pi / 2), SE2(-0.5, 1.0, -2.0)
    reset()
    assert st._settle(answer(true_tf, v1), v1, 1.0) and len(st.teacher_aligned) == 1
    assert not st._confirmed
    first = st.teacher_aligned[0].copy()
    assert st._settle(answer(true_tf, v2), v2, 1.0) and st._confirmed
    assert np.array_equal(st.teacher_aligned[0], first)
    assert st._settle(answer(wrong_tf, v3), v3, 1.0)  # one answer against two: kept
    assert np.array_equal(st.teacher_aligned[0], first) and st._confirmed

    reset()
    assert st._settle(answer(wrong_tf, v1), v1, 1.0) and st.teacher_aligned
    assert not st._settle(answer(true_tf, v2), v2, 1.0)  # contradicted: dropped
    assert st.teacher_aligned == [] and st._doubted
    assert not st._settle(answer(wrong_tf, v3), v3, 1.0)  # doubted: one answer is not merged
    assert st.teacher_aligned == []
    assert st._settle(answer(wrong_tf, v1), v1, 1.0) and st._confirmed  # two in a row agree
    assert len(st.teacher_aligned) == 1

    # The same place 0.9 m apart agrees at 1 m; 45°+ apart in heading does not.
    reset()
    near = SE2(0.9, 0.0, 0.0) @ true_tf
    assert st._same_place(true_tf, near, 1.0) and not st._same_place(true_tf, near, 0.5)
    turned = SE2(0.0, 0.0, np.pi / 4 + 0.05) @ true_tf
    assert not st._same_place(true_tf, turned, 1e6)
