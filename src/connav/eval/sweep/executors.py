"""A sweep's workers and its three executors: serial (this process), a process pool
(``spawn``), and Ray actors; each hands every finished row to the caller's ``on_row``.

* **Groups.** One worker runs a group (the tasks of one scene, scenario, target and seed)
  in order: its teacher history, the history's embeddings and the proxy's structures are
  built once and shared by every P^E of ``proposed`` (``EpisodeRunner`` caches them per
  episode), and dropped when the worker moves to the next group (a 224² history is
  ~100 MB: keeping them all would not fit).
* **Identical rows.** Every executor runs the same groups with the same code, one torch
  thread each (a different thread count may change float sums), and each row depends on
  its task alone: rows are identical whatever the executor, but for ``wall_s`` and ``run``.
* **Scenes from folders.** Every executor loads the scene from its folder (a generated
  house is saved and loaded back before the first episode): the GLB stores float32
  vertices, so an in-memory house would render a hair differently from a loaded one.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_mod
import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from connav.agent import AgentConfig
from connav.allocator import keep_freed_memory
from connav.errors import ConnavError
from connav.eval.episode import TransferConfig
from connav.eval.sweep.config import SweepConfig, remote_teacher
from connav.eval.sweep.tasks import ScenePlan, Task, group_of
from connav.transfer.network import RemoteTeacher
from connav.world.scene import Scene

EXECUTORS = ("serial", "process", "ray")
# Proxies a worker keeps across groups when students have several teachers (each target's
# teacher is then asked in several groups): ~12 MB each at 224 px.
KEEP_PROXIES = 128


@dataclass(frozen=True)
class _Settings:
    """What every episode of a sweep shares besides its task."""

    agent: AgentConfig
    anchor: str
    teacher_camera_px: int
    teacher: RemoteTeacher | None = None
    hypotheses: int = 5
    teachers: int = 1
    teacher_choice: str = "auction"


def settings_of(cfg: SweepConfig) -> _Settings:
    """What every episode of ``cfg`` shares (its remote teacher checked)."""
    return _Settings(
        cfg.agent,
        cfg.anchor,
        cfg.teacher_camera_px,
        remote_teacher(cfg),
        cfg.hypotheses,
        cfg.teachers,
        cfg.teacher_choice,
    )


class _Worker:
    """One worker's episode runners, one per scene, built on first use. ``scenes`` maps a
    scene key to a ``Scene``, a folder (str) or a Ray object reference of a ``Scene``."""

    def __init__(self, scenes: dict[str, Any], settings: _Settings) -> None:
        self.scenes = scenes
        self.settings = settings
        self.runners: dict[str, Any] = {}
        self.group: tuple[str, str, int, int] | None = None

    def runner(self, key: str) -> Any:
        """The :class:`~connav.eval.episode.EpisodeRunner` of scene ``key``."""
        from connav.eval.episode import EpisodeRunner

        if key not in self.runners:
            src = self.scenes[key]
            if isinstance(src, Scene):
                scene = src
            elif isinstance(src, str):
                scene = Scene.load(src)
            else:
                import ray

                scene = ray.get(src)
            self.runners[key] = EpisodeRunner(scene, view_cache=True, reuse_p_e=True)
        return self.runners[key]

    def run(self, task: Task) -> dict[str, Any]:
        row: dict[str, Any] = self.outcome(task).record()
        return row

    def outcome(self, task: Task) -> Any:
        """The :class:`~connav.eval.episode.EpisodeOutcome` of one task."""
        group = group_of(task)
        if self.group is not None and group != self.group and self.group[0] in self.runners:
            # The previous group's teacher side is not needed again (groups are contiguous).
            keep = KEEP_PROXIES if self.settings.teachers > 1 else 0
            self.runners[self.group[0]].forget_teachers(keep)
        self.group = group
        runner = self.runner(task.scene)
        transfer = None
        if task.localizer is not None:
            transfer = TransferConfig(
                localizer=task.localizer,
                p_error=task.p_e or 0.0,
                anchor=self.settings.anchor,
                teacher_camera_px=self.settings.teacher_camera_px,
                hypotheses=self.settings.hypotheses,
                teachers=self.settings.teachers,
                choice=self.settings.teacher_choice,
                answer_form=task.answer_form,
            )
        return runner.run(
            task.target,
            task.scenario,
            task.method,
            task.seed,
            agent=self.settings.agent,
            transfer=transfer,
            teacher=self.settings.teacher,
            student_start=task.start,
        )


def episode_worker(cfg: SweepConfig, scenes: dict[str, Any]) -> _Worker:
    """A worker that runs the tasks of ``cfg`` in this process (``scenes``: key → Scene or
    folder), e.g. to re-run an episode of a store for its picture."""
    return _Worker(scenes, settings_of(cfg))


@contextmanager
def _one_torch_thread() -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # the workers' setting: same float sums, same rows
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _fail_message(task: Task, exc: BaseException) -> str:
    cause = getattr(exc, "cause", None) or exc  # a Ray task error wraps the worker's
    text = " ".join(str(cause).split()) or type(cause).__name__
    return f"episode {task.key()} failed: {type(cause).__name__}: {text}"


OnRow = Callable[[Task, dict[str, Any]], None]


def _run_serial(
    groups: list[list[Task]], scenes: dict[str, Any], settings: _Settings, on_row: OnRow
) -> None:
    worker = _Worker(scenes, settings)
    with _one_torch_thread():
        for group in groups:
            for task in group:
                try:
                    row = worker.run(task)
                except Exception as exc:
                    raise ConnavError(_fail_message(task, exc)) from exc
                on_row(task, row)


_PROC_WORKER: _Worker | None = None
_PROC_QUEUE: Any = None


def _die_with_parent(parent_pid: int) -> None:
    """End this worker when the sweep's process ends, even by SIGKILL (Linux's
    ``PR_SET_PDEATHSIG``), instead of running on alone; elsewhere a worker ends when it next
    finds its pipe closed."""
    if sys.platform.startswith("linux"):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # the parent died before the call
        os._exit(1)


def _proc_init(q: Any, folders: dict[str, str], settings: _Settings, parent_pid: int) -> None:
    global _PROC_WORKER, _PROC_QUEUE
    import torch

    _die_with_parent(parent_pid)
    keep_freed_memory()
    torch.set_num_threads(1)  # one core per worker process
    _PROC_QUEUE = q
    _PROC_WORKER = _Worker(dict(folders), settings)


def _proc_group(index: int, group: list[Task]) -> None:
    # Rows go back one by one on the queue, so the parent commits each as it finishes;
    # "done" follows a group's rows on the same queue (one feeder per process keeps order).
    assert _PROC_WORKER is not None
    for task in group:
        try:
            row = _PROC_WORKER.run(task)
        except Exception as exc:
            _PROC_QUEUE.put(("error", index, task, _fail_message(task, exc)))
            return
        _PROC_QUEUE.put(("row", index, task, row))
    _PROC_QUEUE.put(("done", index, None, None))


def _run_process(
    groups: list[list[Task]],
    folders: dict[str, str],
    settings: _Settings,
    workers: int,
    on_row: OnRow,
) -> None:
    from concurrent.futures import ProcessPoolExecutor

    # spawn: a worker starts clean (no forked embree/torch thread pools of the parent).
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    pool = ProcessPoolExecutor(
        max_workers=workers,
        mp_context=ctx,
        initializer=_proc_init,
        initargs=(q, folders, settings, os.getpid()),
    )
    error: str | None = None
    clean = False  # no exception on the way out: the rows still to come may be committed
    futures = [pool.submit(_proc_group, i, g) for i, g in enumerate(groups)]
    try:
        pending = len(groups)
        while pending and error is None:
            try:
                kind, _, task, payload = q.get(timeout=0.5)
            except queue_mod.Empty:
                for f in futures:
                    if f.done() and f.exception() is not None:
                        raise ConnavError(
                            f"a worker process died ({f.exception()}); out of memory, or a "
                            "script that calls run_sweep without an "
                            "`if __name__ == '__main__':` guard?"
                        ) from None
                continue
            if kind == "row":
                on_row(task, payload)
            elif kind == "done":
                pending -= 1
            else:
                error = payload
        clean = True
    finally:
        for f in futures:
            f.cancel()  # the groups not started (shutdown(wait=False) would forget the workers)
        # Read on while the running groups finish: a worker cannot exit with rows still in
        # its pipe, and after an episode's error the others' rows are worth keeping.
        while True:
            try:
                kind, _, task, payload = q.get(timeout=0.2)
            except queue_mod.Empty:
                if all(f.done() for f in futures):
                    break
                continue
            if kind == "row" and clean:
                on_row(task, payload)
        pool.shutdown(wait=True)
        q.close()
    if error is not None:
        raise ConnavError(error)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConnavError("the ray executor needs Ray: pip install 'connav[ray]'") from None
    return ray


class _RayWorker(_Worker):
    """A Ray actor's state: ``_Worker`` with one torch thread."""

    def __init__(self, scenes: dict[str, Any], settings: _Settings) -> None:
        import torch

        keep_freed_memory()
        torch.set_num_threads(1)
        super().__init__(scenes, settings)


def _run_ray(
    groups: list[list[Task]],
    scenes: dict[str, Scene],
    settings: _Settings,
    workers: int | None,
    address: str | None,
    on_row: OnRow,
) -> None:
    ray = _import_ray()
    started = not ray.is_initialized()
    if started:
        try:
            if address:
                ray.init(address=address, logging_level="WARNING")
            else:
                ray.init(
                    num_cpus=workers or os.cpu_count() or 1,
                    include_dashboard=False,
                    logging_level="WARNING",
                    # A local cluster serves this machine only: keep its sockets on loopback.
                    _node_ip_address="127.0.0.1",
                )
        except Exception as exc:
            raise ConnavError(f"cannot start or reach Ray: {' '.join(str(exc).split())}") from exc
    actors: list[Any] = []
    try:
        n = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        n = max(1, min(n, len(groups)))
        # The scenes travel through the object store: a cluster's nodes need no shared disk.
        refs = {k: ray.put(s) for k, s in scenes.items()}
        actor_cls = ray.remote(num_cpus=1)(_RayWorker)
        actors = [actor_cls.remote(refs, settings) for _ in range(n)]
        todo = iter(groups)
        in_flight: dict[Any, tuple[int, Task]] = {}
        outstanding = [0] * n

        def feed(a: int) -> None:
            # Calls from one caller run in order on an actor: a group stays together.
            group = next(todo, None)
            if group is None:
                return
            for task in group:
                in_flight[actors[a].run.remote(task)] = (a, task)
            outstanding[a] += len(group)

        for a in range(n):
            feed(a)
        while in_flight:
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in ready:
                a, task = in_flight.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as exc:
                    raise ConnavError(_fail_message(task, exc)) from exc
                on_row(task, row)
                outstanding[a] -= 1
                if outstanding[a] == 0:
                    feed(a)
    finally:
        for actor in actors:
            ray.kill(actor)
        if started:
            ray.shutdown()


def check_executor(executor: str, workers: int | None, address: str | None) -> None:
    """Refuse an unknown executor or an option it does not take, before anything runs."""
    if executor not in EXECUTORS:
        raise ConnavError(f"unknown executor {executor!r} (known: {', '.join(EXECUTORS)})")
    if workers is not None and workers < 1:
        raise ConnavError(f"--workers must be >= 1, got {workers}")
    if executor == "serial" and workers not in (None, 1):
        raise ConnavError("--workers applies to the process and ray executors")
    if address is not None and executor != "ray":
        raise ConnavError("--address applies to the ray executor")
    if executor == "ray":
        _import_ray()


def run_groups(
    executor: str,
    groups: list[list[Task]],
    plans: list[ScenePlan],
    settings: _Settings,
    workers: int | None,
    address: str | None,
    on_row: OnRow,
) -> None:
    """Run ``groups`` on the scenes of ``plans`` (saved: see the module docstring) with
    ``executor``, handing each row to ``on_row`` as it finishes."""
    if not groups:
        return
    if executor == "serial":
        _run_serial(groups, {p.key: p.scene for p in plans}, settings, on_row)
    elif executor == "process":
        n = max(1, min(workers or os.cpu_count() or 1, len(groups)))
        folders = {p.key: str(p.folder) for p in plans}
        _run_process(groups, folders, settings, n, on_row)
    else:
        _run_ray(groups, {p.key: p.scene for p in plans}, settings, workers, address, on_row)
