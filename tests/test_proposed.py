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
