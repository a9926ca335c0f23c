"""How good is the learned localiser on a generated house?

The teacher's history is the first half of a tour of the house (``connav.data.tour``),
recorded at the teacher's camera; the classifier and the verifier are trained on 80 % of its
views (seeded split). Three query sets:

* **held-out**: the other 20 % of the teacher's views — top-1 / top-5 accuracy of the class;
* **revisits**: views at the student's camera from near the teacher's own poses (up to
  ``jitter_m`` away and ``jitter_deg`` turned, on free floor) that still fall in a place the
  teacher visited — what a student standing about where the teacher stood sends;
* **novel**: views of the tour's second half from places the teacher never visited.

The effective P^E is the fraction of revisit answers whose top-1 class is wrong, among those
the verifier accepts (the paper's P^E counts wrong places; a ``novel`` answer merges nothing).
Ground truth is read here, and only here, to score the answers.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from connav.config import WorldConfig
from connav.data.history import record_history
from connav.data.tour import teacher_tour
from connav.geometry import SE2
from connav.perception.placenet import OrbConfig, PlaceNetConfig
from connav.transfer.images import ImageEncoding, decode_image
from connav.transfer.localizers import LearnedLocalizer
from connav.world.scene import Scene
from connav.world.sim import IndoorSim


@dataclass(frozen=True)
class LocalizerEval:
    teacher_views: int
    classes: int
    held_out: int
    held_out_top1: float
    held_out_top5: float
    revisits: int
    revisit_top1: float  # classifier alone, before verification
    revisit_accepted: float  # fraction the verifier accepts
    revisit_accepted_top1: float  # top-1 right among the accepted
    effective_p_e: float  # 1 - revisit_accepted_top1
    novel: int
    novel_rejected: float
    train_s: float
    # Per query, the verifier's inlier count against its top-1 class (to study thresholds).
    revisit_inliers: np.ndarray = dataclasses.field(repr=False, default_factory=lambda: np.zeros(0))
    revisit_correct: np.ndarray = dataclasses.field(repr=False, default_factory=lambda: np.zeros(0))
    novel_inliers: np.ndarray = dataclasses.field(repr=False, default_factory=lambda: np.zeros(0))

    def as_dict(self) -> dict[str, Any]:
        """The scalar figures, rounded."""
        return {
            f.name: (round(v, 4) if isinstance(v := getattr(self, f.name), float) else v)
            for f in dataclasses.fields(self)
            if f.repr
        }


def evaluate_localizer(
    scene: Scene,
    seed: int = 0,
    config: PlaceNetConfig | None = None,
    orb: OrbConfig | None = None,
    teacher_px: int = 224,
    student_px: int = 128,
    world: WorldConfig | None = None,
    max_queries: int = 300,
    jitter_m: float = 0.3,
    jitter_deg: float = 15.0,
) -> LocalizerEval:
    """The figures of the module docstring, the queries as rendered (no wire codec)."""
    return evaluate_query_encodings(
        scene,
        (None,),
        seed,
        config,
        orb,
        teacher_px,
        student_px,
        world,
        max_queries,
        jitter_m,
        jitter_deg,
    )[0][1]


def evaluate_query_encodings(
    scene: Scene,
    encodings: tuple[ImageEncoding | None, ...],
    seed: int = 0,
    config: PlaceNetConfig | None = None,
    orb: OrbConfig | None = None,
    teacher_px: int = 224,
    student_px: int = 128,
    world: WorldConfig | None = None,
    max_queries: int = 300,
    jitter_m: float = 0.3,
    jitter_deg: float = 15.0,
) -> list[tuple[int, LocalizerEval]]:
    """One localiser trained once, scored with the query images sent in each encoding (as
    the proxy decodes them; ``None``: the rendered arrays): per encoding the median query
    size [bytes] (0 for ``None``) and the figures."""
    cfg = world or WorldConfig()
    sim = IndoorSim(scene, cfg)
    tour = teacher_tour(sim.nav, seed)
    half = len(tour) // 2
    teacher, later = tour[:half], tour[half:]
    t_cam = dataclasses.replace(cfg.camera, width_px=teacher_px, height_px=teacher_px)
    s_cam = dataclasses.replace(cfg.camera, width_px=student_px, height_px=student_px)
    history = record_history(sim.renderer, teacher, t_cam)
    rng = np.random.default_rng([seed, 0x10C])
    test = np.zeros(half, dtype=bool)
    test[rng.choice(half, size=half // 5, replace=False)] = True
    t0 = time.perf_counter()
    loc = LearnedLocalizer.train(history.rgb[~test], teacher[~test], config, orb)
    train_s = time.perf_counter() - t0
    places = loc.places

    def truth(poses: np.ndarray) -> np.ndarray:
        return np.array([(-1 if (k := places.place_of(SE2(*p))) is None else k) for p in poses])

    held = np.flatnonzero(test)
    held_true = truth(teacher[held])
    prob = loc.classifier.probabilities(history.rgb[held])
    top5 = np.argsort(-prob, axis=1)[:, :5]
    known = held_true >= 0  # a held-out view can lie in a class no training view has
    top1_ok = top5[known, 0] == held_true[known]
    top5_ok = (top5[known] == held_true[known, None]).any(axis=1)

    later_true = truth(later)
    nov_poses = later[rng.permutation(np.flatnonzero(later_true < 0))[:max_queries]]
    base = teacher[rng.choice(half, size=3 * max_queries)]
    r = jitter_m * np.sqrt(rng.random(len(base)))
    a = rng.uniform(-np.pi, np.pi, len(base))
    near = base + np.column_stack(
        [r * np.cos(a), r * np.sin(a), np.radians(rng.uniform(-jitter_deg, jitter_deg, len(base)))]
    )
    near_true = truth(near)
    ok = (near_true >= 0) & sim.nav.is_traversable(near[:, :2])
    rev_poses = near[ok][:max_queries]
    rev_true = near_true[ok][:max_queries]
    rev, nov = rev_poses, nov_poses
    rendered = record_history(sim.renderer, np.concatenate([rev, nov]), s_cam).rgb
    out = []
    for enc in encodings:
        size, later_rgb = 0, rendered
        if enc is not None:
            blobs = [enc.encode(im) for im in rendered]
            size = int(np.median([len(b) for b in blobs]))
            later_rgb = np.stack([decode_image(b) for b in blobs])
        rev_rgb, nov_rgb = later_rgb[: len(rev)], later_rgb[len(rev) :]
        res = _score(loc, rev_rgb, rev_true, nov_rgb)
        out.append(
            (
                size,
                dataclasses.replace(
                    res,
                    teacher_views=int((~test).sum()),
                    classes=len(places),
                    held_out=int(known.sum()),
                    held_out_top1=float(top1_ok.mean()),
                    held_out_top5=float(top5_ok.mean()),
                    train_s=train_s,
                ),
            )
        )
    return out


def _score(
    loc: LearnedLocalizer, rev_rgb: np.ndarray, rev_true: np.ndarray, nov_rgb: np.ndarray
) -> LocalizerEval:
    """The revisit and novel figures of one set of query images (the rest left 0)."""
    rev, nov = rev_rgb, nov_rgb
    rev_top = np.argmax(loc.classifier.probabilities(rev_rgb), axis=1) if len(rev) else []
    rev_ok = np.asarray(rev_top) == rev_true
    assert loc.verifier is not None
    need = loc.verifier.config.min_inliers
    rev_in = np.array([loc.verifier.inliers(im, int(k)) for im, k in zip(rev_rgb, rev_top)])
    nov_top = np.argmax(loc.classifier.probabilities(nov_rgb), axis=1) if len(nov) else []
    nov_in = np.array([loc.verifier.inliers(im, int(k)) for im, k in zip(nov_rgb, nov_top)])
    rev_acc, nov_acc = rev_in >= need, nov_in >= need
    acc_top1 = float(rev_ok[rev_acc].mean()) if rev_acc.any() else float("nan")
    return LocalizerEval(
        teacher_views=0,
        classes=0,
        held_out=0,
        held_out_top1=0.0,
        held_out_top5=0.0,
        revisits=len(rev),
        revisit_top1=float(rev_ok.mean()) if len(rev) else float("nan"),
        revisit_accepted=float(rev_acc.mean()) if len(rev) else float("nan"),
        revisit_accepted_top1=acc_top1,
        effective_p_e=1.0 - acc_top1,
        novel=len(nov),
        novel_rejected=float(1.0 - nov_acc.mean()) if len(nov) else float("nan"),
        train_s=0.0,
        revisit_inliers=rev_in,
        revisit_correct=rev_ok,
        novel_inliers=nov_in,
    )
