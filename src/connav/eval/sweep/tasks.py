"""A sweep's episodes: the :class:`Task` of each, their fixed order and groups, and the
scenes they run on (:func:`resolve`).

* **Scenes.** Each entry of ``scenes`` is a scene folder (``scene.glb`` + ``scene.json``,
  relative paths from the current directory) or ``house:SEED``, a procedural house that is
  generated once into ``scene_cache/house_SEED_gV`` (V = the generator's version, so a new
  generator never reuses an old file) and loaded from there after. The entry, as written,
  is the row's ``scene``.
* **Order and grouping.** Tasks come in a fixed order: scene, scenario, target, seed, then
  the methods as listed and P^E as listed. The tasks of one (scene, scenario, target, seed)
  form a *group* that one worker runs in order (see :mod:`connav.eval.sweep.executors`).
* **An episodes file.** With ``episodes`` the tasks are the file's episodes in its order
  (each with its methods and P^E), on the scene folder each ``scene_id`` names; the folder's
  path is the row's ``scene``, and the file's start is the student's (``Task.start``), so an
  exported episode runs as the grid's own episode does, row for row. An episode's teacher
  drive is made from its (scenario, target, seed), as the grid's is.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from connav.errors import ConnavError
from connav.eval.sweep.config import (
    SweepConfig,
    check_episodes,
    field_error,
    house_seed,
    validate,
)
from connav.geometry import SE2
from connav.world.scene import Scene

NO_P_E = -1.0  # key sentinel: the row has no P^E
NO_LOCALIZER = ""  # key sentinel: the row has no localiser


class Task(NamedTuple):
    """One episode of a sweep; ``p_e`` and ``localizer`` are None where they do not apply;
    ``start`` (world frame) is an episodes file's student start, None for the generated one.
    The start is not part of the key: a file's (scene, scenario, target, seed) are unique.
    ``answer_form``: the form ``proposed`` asks the teacher's map in (``sparse`` for the
    baselines); not part of the key either: one database holds one form (see the store)."""

    scene: str
    scenario: str
    target: int
    seed: int
    method: str
    p_e: float | None
    localizer: str | None
    start: SE2 | None = None
    answer_form: str = "sparse"

    def key(self) -> tuple[str, str, str, float, str, int, int]:
        """The store's primary key, with the sentinels for None."""
        return (
            self.scene,
            self.scenario,
            self.method,
            NO_P_E if self.p_e is None else self.p_e,
            NO_LOCALIZER if self.localizer is None else self.localizer,
            self.target,
            self.seed,
        )


def expand_tasks(cfg: SweepConfig, target_ids: dict[str, list[int]]) -> list[Task]:
    """Every task of the grid in the fixed order (scene, scenario, target, seed, method,
    P^E); ``target_ids`` are each scene's resolved targets (see :func:`resolve`)."""
    return [
        task
        for scene in cfg.scenes
        for scenario in cfg.scenarios
        for target in target_ids[scene]
        for seed in cfg.seeds
        for task in _method_tasks(cfg, scene, scenario, target, seed, None)
    ]


def _variants(cfg: SweepConfig) -> list[tuple[float | None, str | None]]:
    """The (P^E, localiser) runs of ``proposed``."""
    if cfg.localizer == "synthetic":
        return [(pe, "synthetic") for pe in cfg.p_errors]
    return [(None, cfg.localizer)]


def _method_tasks(
    cfg: SweepConfig, scene: str, scenario: str, target: int, seed: int, start: SE2 | None
) -> list[Task]:
    """The tasks of one (scene, scenario, target, seed): the methods as listed, P^E as
    listed."""
    variants = _variants(cfg)
    return [
        Task(scene, scenario, target, seed, "proposed", pe, loc, start, cfg.answer_form)
        if method == "proposed"
        else Task(scene, scenario, target, seed, method, None, None, start)
        for method in cfg.methods
        for pe, loc in (variants if method == "proposed" else [(None, None)])
    ]


def group_tasks(tasks: list[Task]) -> list[list[Task]]:
    """Consecutive tasks of one (scene, scenario, target, seed), in order: a worker runs a
    group in one go so that its teacher side is built once."""
    groups: list[list[Task]] = []
    for t in tasks:
        if groups and group_of(groups[-1][0]) == group_of(t):
            groups[-1].append(t)
        else:
            groups.append([t])
    return groups


def group_of(t: Task) -> tuple[str, str, int, int]:
    """The group of a task: (scene, scenario, target, seed)."""
    return (t.scene, t.scenario, t.target, t.seed)


@dataclass
class ScenePlan:
    """A scene of a sweep: its key (the config's entry), its folder, and the scene once
    loaded (or generated, not yet saved when ``generated``)."""

    key: str
    folder: Path
    scene: Scene
    generated: bool = False
    # Targets of the grid that no traversable cell can detect (marked by scene import):
    # their episodes cannot be made, so the sweep skips them.
    undetectable: list[int] = field(default_factory=list)


def _cache_folder(cfg: SweepConfig, seed: int) -> Path:
    from connav.world.houses import GENERATOR_VERSION

    return Path(cfg.scene_cache) / f"house_{seed}_g{GENERATOR_VERSION}"


def resolve(cfg: SweepConfig) -> tuple[list[ScenePlan], list[Task]]:
    """Load (or generate in memory) every scene, resolve the targets and expand the grid;
    writes nothing. A bad target or an unreadable scene is refused naming the field; a target
    marked undetectable is left out of the tasks (see :attr:`ScenePlan.undetectable`)."""
    from connav.world.houses import generate_house

    if cfg.episodes is not None:
        return _resolve_episodes(cfg)
    validate(cfg)
    plans: list[ScenePlan] = []
    ids: dict[str, list[int]] = {}
    for i, spec in enumerate(cfg.scenes):
        seed = house_seed(spec)
        try:
            if seed is None:
                plan = ScenePlan(spec, Path(spec), Scene.load(spec))
            else:
                folder = _cache_folder(cfg, seed)
                if (folder / "scene.json").is_file():
                    plan = ScenePlan(spec, folder, Scene.load(folder))
                else:
                    plan = ScenePlan(spec, folder, generate_house(seed), generated=True)
        except ConnavError as exc:
            raise ConnavError(f"config field 'scenes[{i}]': {exc}") from exc
        plans.append(plan)
        targets = sorted(o.id for o in plan.scene.targets)
        t = cfg.targets
        if isinstance(t, str):
            ids[spec] = targets
        elif isinstance(t, int):
            if t > len(targets):
                raise field_error(
                    "targets", f"asks for {t} targets, scene {spec!r} has {len(targets)}"
                )
            ids[spec] = targets[:t]
        else:
            known = set(targets)
            for v in t:
                if v not in known:
                    raise field_error("targets", f"{v} is not a target id of scene {spec!r}")
            ids[spec] = list(t)
        lost = {o.id for o in plan.scene.targets if not o.detectable}
        plan.undetectable = [v for v in ids[spec] if v in lost]
        ids[spec] = [v for v in ids[spec] if v not in lost]
    return plans, expand_tasks(cfg, ids)


def _resolve_episodes(cfg: SweepConfig) -> tuple[list[ScenePlan], list[Task]]:
    """:func:`resolve` for an episodes file: its scenes loaded, each episode's target and
    start checked (on the scene's navigation grid, as the simulator will), the tasks in the
    file's order."""
    from connav.config import WorldConfig
    from connav.data.habitat import scene_folder
    from connav.world.navgrid import NavGrid

    assert cfg.episodes is not None
    validate(cfg)
    episodes = check_episodes(cfg)
    world = WorldConfig()  # what EpisodeRunner runs on
    navs: dict[str, NavGrid] = {}
    plans: dict[str, ScenePlan] = {}
    keys: dict[tuple[str, str, int, int], int] = {}
    tasks: list[Task] = []
    for ep in episodes:
        at = f"{cfg.episodes}: episodes[{ep.index}]"
        folder = scene_folder(ep.scene_id, cfg.episodes)
        key = str(folder)
        if key not in plans:
            try:
                plans[key] = ScenePlan(key, folder, Scene.load(folder))
            except ConnavError as exc:
                raise field_error("episodes", f"{at}.scene_id: {exc}") from exc
            navs[key] = NavGrid.from_scene(plans[key].scene, world.robot, world.map.resolution_m)
        plan = plans[key]
        try:
            navs[key].check_pose(ep.student_start)
        except ConnavError as exc:
            raise field_error("episodes", f"{at}.start_position: {exc}") from exc
        obj = next((o for o in plan.scene.targets if o.id == ep.target_id), None)
        if obj is None:
            raise field_error(
                "episodes", f"{at}.goal_object_id: {ep.target_id} is not a target id of {key}"
            )
        # Two scene ids may name one folder (FOLDER and FOLDER/scene.glb): keys stay unique.
        row = (key, ep.scenario, ep.target_id, ep.seed)
        if row in keys:
            raise field_error(
                "episodes",
                f"{at}: the same scene, scenario, target and seed as episodes[{keys[row]}]",
            )
        keys[row] = ep.index
        if not obj.detectable:
            if ep.target_id not in plan.undetectable:
                plan.undetectable.append(ep.target_id)
            continue
        tasks.extend(_method_tasks(cfg, key, ep.scenario, ep.target_id, ep.seed, ep.student_start))
    return list(plans.values()), tasks
