"""A sweep's config: the grid (:class:`SweepConfig`), its presets, YAML in and out, and its
validation.

* **Validation first.** Every field is checked (here), the scenes are loaded and the targets
  resolved (:func:`connav.eval.sweep.tasks.resolve`), and the database's rule is applied,
  before anything is written: a refused config leaves no database, no scene cache, and runs
  no episode.
* **A remote teacher.** With ``teacher`` (``tcp://HOST:PORT`` of ``connav proxy serve``,
  with ``teacher_key`` and ``client_key`` for CurveZMQ) every ``proposed`` episode asks that
  proxy instead of one built from the episode's own teacher drive; such a proxy runs its
  learned localiser, so ``localizer`` must be ``learned``. Its rows carry ``teacher`` and
  ``transfer_error`` (in ``extra``). See ``docs/network.md``.
* **An episodes file.** With ``episodes`` (a habitat-schema ``.json.gz``, as ``connav dataset
  export`` writes) the file states each episode's scene, scenario, target, seed and start,
  so ``scenes``, ``scenarios``, ``targets`` and ``seeds`` keep their defaults; the methods,
  P^E and the student's settings apply to every episode of it. The file is read and every
  episode checked here (see :mod:`connav.data.habitat` and ``docs/ecosystem_habitat.md``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from connav.agent import AgentConfig
from connav.config import from_dict, load_yaml_mapping, to_dict
from connav.data.episodes import SCENARIOS
from connav.errors import ConnavError, is_int
from connav.eval.episode import LOCALIZERS, MAX_TEACHERS, METHODS, TEACHER_CHOICES
from connav.transfer.localizers import ANCHORS
from connav.transfer.network import DEFAULT_RETRIES, DEFAULT_TIMEOUT_S, RemoteTeacher
from connav.transfer.transport import parse_answer_form

if TYPE_CHECKING:
    from connav.data.habitat import DatasetEpisode

PRESETS = ("paper", "search")
_HOUSE_PREFIX = "house:"


@dataclass(frozen=True)
class SweepConfig:
    """A sweep's grid; the defaults are the paper's experiment (see :mod:`connav.eval.runner`).

    ``targets``: ``"all"`` (every target of each scene), ``N`` (each scene's first N target
    ids, in id order) or a list of target ids (each must be a target of every scene).
    ``p_errors`` apply to ``proposed`` with the ``synthetic`` localiser only; ``anchor`` is
    that localiser's pose of a right answer. ``agent`` overrides the student's settings
    (e.g. ``max_steps``); its ``method`` comes from ``methods`` and may not be set.
    ``teachers``: ``proposed`` asks among its own teacher and ``teachers - 1`` whose
    histories are elsewhere in the house, taking one by ``teacher_choice`` (``auction`` or
    ``random``; see ``TransferConfig``). ``teacher_camera_px``: the side of the teacher's views [px]. ``hypotheses``: how many of
    the localiser's hypotheses ``proposed`` merges (the paper's top N = 5). ``teacher``: a
    remote proxy (``tcp://HOST:PORT``) that every ``proposed`` episode asks instead, with its
    CurveZMQ keys (``teacher_key``: its public ``NAME.key``; ``client_key``: the students'
    ``NAME.key_secret``) and the student's wait for one reply and retries. ``episodes``: a
    habitat-schema episodes file (``.json.gz``) to run instead of the grid's episodes.
    ``answer_form``: the form ``proposed`` asks the teacher's map in
    (``connav.transfer.transport.ANSWER_FORMS``); the store's key holds no form, so a sweep of
    another form than ``sparse`` needs a database of its own (the store refuses to mix them),
    and its YAML names the form only when it is not ``sparse``.
    """

    scenes: tuple[str, ...] = ("house:0",)
    scenarios: tuple[str, ...] = ("start", "start_goal")
    methods: tuple[str, ...] = ("proposed", "wo_merge", "frontier")
    p_errors: tuple[float, ...] = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
    localizer: str = "synthetic"
    anchor: str = "view"
    targets: int | tuple[int, ...] | str = 100
    seeds: tuple[int, ...] = (0,)
    agent: AgentConfig = field(default_factory=AgentConfig)
    teacher_camera_px: int = 224
    hypotheses: int = 5
    scene_cache: str = "out/scenes"
    teacher: str | None = None
    teacher_key: str | None = None
    client_key: str | None = None
    teacher_timeout_s: float = DEFAULT_TIMEOUT_S
    teacher_retries: int = DEFAULT_RETRIES
    episodes: str | None = None
    teachers: int = 1
    teacher_choice: str = "auction"
    answer_form: str = "sparse"


# The grid's episode axes: an episodes file states them itself.
_EPISODE_AXES = ("scenes", "scenarios", "targets", "seeds")


def preset(name: str) -> SweepConfig:
    """A named sweep: ``paper`` = the paper's 1,600 episodes with the paper's student, exactly
    as written; ``search`` = the same grid with the default, detector-aware student
    (``SweepConfig()``)."""
    if name == "paper":
        # The first cell head (features only), as when the published rows were run.
        return SweepConfig(agent=AgentConfig(student="paper", cell_head="features"))
    if name == "search":
        return SweepConfig()
    raise ConnavError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")


def field_error(name: str, message: str) -> ConnavError:
    return ConnavError(f"config field '{name}': {message}")


def _coerce_targets(value: Any) -> int | tuple[int, ...] | str:
    if isinstance(value, str):
        return value
    if isinstance(value, bool):
        raise field_error("targets", f"must be 'all', a count or a list of ids, got {value!r}")
    if isinstance(value, int):
        return value
    if isinstance(value, list | tuple):
        for i, v in enumerate(value):
            if not is_int(v):
                raise ConnavError(f"config field 'targets[{i}]' must be an integer, got {v!r}")
        return tuple(value)
    raise field_error("targets", f"must be 'all', a count or a list of ids, got {value!r}")


def sweep_from_dict(data: dict[str, Any]) -> SweepConfig:
    """A validated ``SweepConfig`` from a nested dict (unknown or bad fields refused by
    name, by the project's config loader plus :func:`validate`)."""
    rest = dict(data)
    agent = rest.get("agent")
    if isinstance(agent, dict) and "method" in agent:
        raise ConnavError("config field 'agent.method' is set by 'methods'; remove it")
    has_targets = "targets" in rest
    targets = _coerce_targets(rest.pop("targets", None)) if has_targets else None
    cfg = from_dict(SweepConfig, rest)
    if targets is not None:
        cfg = dataclasses.replace(cfg, targets=targets)
    validate(cfg)
    return cfg


def sweep_to_dict(cfg: SweepConfig) -> dict[str, Any]:
    """A plain dict that :func:`sweep_from_dict` reads back (``agent.method`` left out)."""
    d = to_dict(cfg)
    d["agent"].pop("method", None)
    if d.get("answer_form") == "sparse":  # the configs of sweeps before the forms, unchanged
        del d["answer_form"]
    return d


def dump_sweep_config(cfg: SweepConfig) -> str:
    """The config as YAML, a valid sweep config file."""
    return yaml.safe_dump(sweep_to_dict(cfg), sort_keys=False)


def load_sweep_config(path: str | Path) -> SweepConfig:
    """A validated ``SweepConfig`` from a YAML file (the errors of ``config.load_config``)."""
    return sweep_from_dict(load_yaml_mapping(path))


def _check_names(name: str, values: tuple[str, ...], known: tuple[str, ...], what: str) -> None:
    if not values:
        raise field_error(name, f"is empty (known: {', '.join(known)})")
    for i, v in enumerate(values):
        if v not in known:
            raise ConnavError(
                f"config field '{name}[{i}]': unknown {what} {v!r} (known: {', '.join(known)})"
            )
    _check_unique(name, values)


def _check_unique(name: str, values: tuple[Any, ...]) -> None:
    seen: set[Any] = set()
    for v in values:
        if v in seen:
            raise field_error(name, f"{v!r} is listed twice")
        seen.add(v)


def house_seed(spec: str) -> int | None:
    """The seed of a ``house:SEED`` entry; None for a folder."""
    if not spec.startswith(_HOUSE_PREFIX):
        return None
    text = spec[len(_HOUSE_PREFIX) :]
    if not text.isdigit():
        raise ConnavError(f"config field 'scenes': {spec!r} must be house:SEED with SEED >= 0")
    return int(text)


def check_episodes(cfg: SweepConfig) -> list[DatasetEpisode]:
    """The episodes of ``cfg.episodes`` (``DatasetEpisode``), read and checked, each one's
    scene folder found; refused naming the field, the episode index and its field."""
    from connav.data.habitat import read_dataset, scene_folder

    assert cfg.episodes is not None
    if not cfg.episodes:
        raise field_error("episodes", "is an empty string")
    for name in _EPISODE_AXES:
        if getattr(cfg, name) != SweepConfig.__dataclass_fields__[name].default:
            raise field_error(
                name,
                "does not apply with 'episodes' (the file states each episode's scene, "
                "scenario, target and seed)",
            )
    try:
        episodes = read_dataset(cfg.episodes)
        for ep in episodes:
            try:
                scene_folder(ep.scene_id, cfg.episodes)
            except ConnavError as exc:
                raise ConnavError(f"{cfg.episodes}: episodes[{ep.index}].{exc}") from exc
    except ConnavError as exc:
        raise field_error("episodes", str(exc)) from exc
    return episodes


def validate(cfg: SweepConfig) -> None:
    """Refuse a broken config, naming the field; needs no scene (see :func:`resolve`)."""
    if cfg.episodes is not None:
        check_episodes(cfg)
    if not cfg.scenes:
        raise field_error("scenes", "is empty")
    for i, spec in enumerate(cfg.scenes):
        if not spec:
            raise ConnavError(f"config field 'scenes[{i}]' is an empty string")
        if house_seed(spec) is None:
            folder = Path(spec)
            if not folder.is_dir():
                raise ConnavError(f"config field 'scenes[{i}]': scene folder not found: {spec}")
            if not (folder / "scene.json").is_file():
                raise ConnavError(f"config field 'scenes[{i}]': no scene.json in {spec}")
    _check_unique("scenes", cfg.scenes)
    _check_names("scenarios", cfg.scenarios, SCENARIOS, "scenario")
    _check_names("methods", cfg.methods, METHODS, "method")
    if cfg.localizer not in LOCALIZERS:
        raise field_error(
            "localizer", f"unknown localizer {cfg.localizer!r} (known: {', '.join(LOCALIZERS)})"
        )
    if cfg.anchor not in ANCHORS:
        raise field_error("anchor", f"unknown anchor {cfg.anchor!r} (known: {', '.join(ANCHORS)})")
    for i, pe in enumerate(cfg.p_errors):
        if not (math.isfinite(pe) and 0.0 <= pe <= 1.0):
            raise ConnavError(f"config field 'p_errors[{i}]': P^E must be in [0, 1], got {pe}")
    _check_unique("p_errors", cfg.p_errors)
    if "proposed" in cfg.methods and cfg.localizer == "synthetic" and not cfg.p_errors:
        raise field_error(
            "p_errors", "is empty, and proposed with the synthetic localizer needs one"
        )
    t = cfg.targets
    if isinstance(t, str):
        if t != "all":
            raise field_error("targets", f"must be 'all', a count or a list of ids, got {t!r}")
    elif isinstance(t, int):
        if t < 1:
            raise field_error("targets", f"a count of targets must be >= 1, got {t}")
    else:
        if not t:
            raise field_error("targets", "is an empty list")
        for i, v in enumerate(t):
            if v < 0:
                raise ConnavError(f"config field 'targets[{i}]': ids are >= 0, got {v}")
        _check_unique("targets", t)
    if not cfg.seeds:
        raise field_error("seeds", "is empty")
    for i, s in enumerate(cfg.seeds):
        if s < 0:
            raise ConnavError(f"config field 'seeds[{i}]': seeds are >= 0, got {s}")
    _check_unique("seeds", cfg.seeds)
    if cfg.agent.max_steps < 1:
        raise field_error("agent.max_steps", f"must be >= 1, got {cfg.agent.max_steps}")
    if cfg.teacher_camera_px < 32:
        raise field_error("teacher_camera_px", f"must be >= 32, got {cfg.teacher_camera_px}")
    if cfg.hypotheses < 1:
        raise field_error("hypotheses", f"must be >= 1, got {cfg.hypotheses}")
    if not 1 <= cfg.teachers <= MAX_TEACHERS:
        raise field_error("teachers", f"must be in 1..{MAX_TEACHERS}, got {cfg.teachers}")
    if cfg.teacher_choice not in TEACHER_CHOICES:
        raise field_error(
            "teacher_choice",
            f"unknown {cfg.teacher_choice!r} (known: {', '.join(TEACHER_CHOICES)})",
        )
    if cfg.teachers > 1 and cfg.teacher is not None:
        raise field_error("teachers", "several teachers run in process only, not with 'teacher'")
    if not cfg.scene_cache:
        raise field_error("scene_cache", "is an empty string")
    try:
        parse_answer_form(cfg.answer_form)
    except ConnavError as exc:
        raise field_error("answer_form", str(exc)) from exc
    remote_teacher(cfg)


def remote_teacher(cfg: SweepConfig) -> RemoteTeacher | None:
    """The sweep's remote teacher, checked (endpoint, key files), or None."""
    if cfg.teacher is None:
        for name in ("teacher_key", "client_key"):
            if getattr(cfg, name) is not None:
                raise field_error(name, "applies with 'teacher'")
        return None
    if "proposed" in cfg.methods and cfg.localizer != "learned":
        raise field_error(
            "teacher", "a remote teacher runs its own (learned) localiser: set localizer: learned"
        )
    if not (math.isfinite(cfg.teacher_timeout_s) and cfg.teacher_timeout_s > 0):
        raise field_error("teacher_timeout_s", f"must be > 0, got {cfg.teacher_timeout_s}")
    if cfg.teacher_retries < 0:
        raise field_error("teacher_retries", f"must be >= 0, got {cfg.teacher_retries}")
    return RemoteTeacher.from_options(
        cfg.teacher,
        cfg.teacher_key,
        cfg.client_key,
        cfg.teacher_timeout_s,
        cfg.teacher_retries,
        names=("config field 'teacher'", "config field 'teacher_key'", "config field 'client_key'"),
    )
