"""Self-localisation on the teacher's map: where does the student's view stand in the
teacher's frame? The answer is the top-N place hypotheses (SE2 poses of the view in the
teacher frame, with scores), or ``novel``.

Place classes (the paper's): the teacher's view poses binned on a 1 m grid × 45° headings
(:class:`PlaceClasses`); a class's pose is the mean of the teacher's view poses in it.

:class:`SyntheticLocalizer` is the paper's experiment device; it **reads ground truth** (the
student view's true pose in the teacher's frame, from a callback the simulator side supplies).
With probability ``1 − P^E`` its top-1 answer is the oracle's class, otherwise a uniformly
random *other* known class (so the measured top-1 failure rate is P^E). Its draws come from
one ``numpy.random.Generator``, two per call under a lock: a served proxy's concurrent
students take them in the order their requests reach the localiser (about their arrival),
so one student's episode alone is bit-identical to the in-process one, several at once are
not. A view whose true class the teacher never visited is ``novel``. The other N − 1 hypotheses are the known classes
nearest to the top-1 class (position, then heading): the confusions a place classifier makes
are mostly with neighbouring places. Scores are ``1/rank``, normalised to sum to 1.

Each hypothesis is an *anchor*, the pose of the view in the teacher frame that the student
aligns the teacher's map with. ``anchor="class"`` gives every hypothesis its class's pose
(the paper's place classes: up to ~0.5 m and 22.5° from the view, ~1.2 m at 3 m range);
``anchor="view"`` (default) gives a right top-1 answer the view's true pose, as a place
classifier followed by a relative-pose step (PnP on the matched teacher view) would; a wrong
answer and the other hypotheses keep their class poses.

:class:`LearnedLocalizer` is the paper's real one: the place classifier of
``connav.perception.placenet`` trained on the teacher's views and their classes, with the ORB
+ RANSAC check for ``novel``; it reads no ground truth.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from connav.data.history import History
from connav.errors import ConnavError
from connav.geometry import SE2
from connav.perception.placenet import (
    FROZEN_FAST,
    OrbConfig,
    OrbVerifier,
    PlaceNet,
    PlaceNetConfig,
    load_placenet,
    train_placenet,
)

ANCHORS = ("view", "class")


@dataclass(frozen=True)
class Hypothesis:
    pose: SE2  # the student's view in the teacher frame
    score: float


@dataclass(frozen=True)
class LocalizeResult:
    hypotheses: tuple[Hypothesis, ...]  # empty when novel

    @property
    def novel(self) -> bool:
        return not self.hypotheses


class PlaceClasses:
    """Place classes of a teacher trajectory: ``cell_m`` grid × ``360 / heading_bins`` degrees."""

    def __init__(self, poses_xyyaw: np.ndarray, cell_m: float = 1.0, heading_bins: int = 8):
        p = np.asarray(poses_xyyaw, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
            raise ConnavError(f"place classes need (N, 3) poses, got {p.shape}")
        self.cell_m = cell_m
        self.heading_bins = heading_bins
        keys = self.keys_of(p)
        uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
        inverse = inverse.ravel()
        self.keys = uniq  # (C, 3) int: ix, iy, heading bin
        self.view_class = inverse  # (N,) class of each teacher view
        n = len(uniq)
        xy = np.zeros((n, 2))
        np.add.at(xy, inverse, p[:, :2])
        counts = np.bincount(inverse, minlength=n)[:, None]
        xy /= counts
        s = np.bincount(inverse, weights=np.sin(p[:, 2]), minlength=n)
        c = np.bincount(inverse, weights=np.cos(p[:, 2]), minlength=n)
        self.poses = np.column_stack([xy, np.arctan2(s, c)])  # (C, 3) mean pose of each class
        self.view_poses = p
        self._index = {tuple(k): i for i, k in enumerate(uniq.tolist())}

    def __len__(self) -> int:
        return len(self.keys)

    def keys_of(self, poses_xyyaw: np.ndarray) -> np.ndarray:
        p = np.atleast_2d(np.asarray(poses_xyyaw, dtype=np.float64))
        ix = np.floor(p[:, 0] / self.cell_m).astype(np.int64)
        iy = np.floor(p[:, 1] / self.cell_m).astype(np.int64)
        width = 2 * math.pi / self.heading_bins
        ih = np.round(p[:, 2] / width).astype(np.int64) % self.heading_bins
        return np.stack([ix, iy, ih], axis=1)

    def class_of(self, pose: SE2) -> int | None:
        """The class index of a pose, or ``None`` if the teacher never viewed from there."""
        key = tuple(self.keys_of(np.array(pose.as_tuple()))[0].tolist())
        return self._index.get(key)

    def place_of(self, pose: SE2) -> int | None:
        """The known place a view at ``pose`` shows: its own class if the teacher visited it,
        else the class of the nearest teacher view within half a cell and half a heading bin
        (a view 10 cm from a teacher view must not be ``novel`` because a cell border lies
        between them); ``None`` otherwise."""
        k = self.class_of(pose)
        if k is not None:
            return k
        d = np.hypot(self.view_poses[:, 0] - pose.x_m, self.view_poses[:, 1] - pose.y_m)
        dyaw = np.abs(np.angle(np.exp(1j * (self.view_poses[:, 2] - pose.yaw_rad))))
        ok = (d <= self.cell_m / 2) & (dyaw <= math.pi / self.heading_bins)
        if not ok.any():
            return None
        i = int(np.argmin(np.where(ok, d, np.inf)))
        return int(self.view_class[i])

    def neighbours(self, k: int) -> np.ndarray:
        """All class indices ordered by distance to class ``k`` (itself first): grid distance,
        then heading-bin distance."""
        d_xy = np.hypot(*(self.keys[:, :2] - self.keys[k, :2]).T)
        dh = np.abs(self.keys[:, 2] - self.keys[k, 2])
        dh = np.minimum(dh, self.heading_bins - dh)
        return np.lexsort((np.arange(len(self)), dh, d_xy))


class SyntheticLocalizer:
    """The paper's synthetic localiser (reads ground truth through ``true_view_in_teacher``:
    the query image → the true pose of that view in the teacher frame, or None if unknown,
    which answers ``novel``)."""

    def __init__(
        self,
        places: PlaceClasses,
        p_error: float,
        true_view_in_teacher: Callable[[np.ndarray | None], SE2 | None],
        rng: np.random.Generator,
        top_n: int = 5,
        anchor: str = "view",
    ) -> None:
        if not 0.0 <= p_error <= 1.0 or not math.isfinite(p_error):
            raise ConnavError(f"P^E must be in [0, 1], got {p_error}")
        if anchor not in ANCHORS:
            raise ConnavError(f"unknown anchor {anchor!r} (known: {', '.join(ANCHORS)})")
        self.anchor = anchor
        self.places = places
        self.p_error = p_error
        self.true_view_in_teacher = true_view_in_teacher
        self.rng = rng
        self.top_n = top_n
        # A served proxy calls this from several worker threads: one call's two draws must
        # stay together, so concurrent calls take their draws in the order they get the lock.
        self._lock = threading.Lock()
        # The uniform draw of every answer so far, in order: an answer failed iff its draw is
        # below P^E, so these say at which other P^E the same queries get the same answers.
        self.draws: list[float] = []

    def localize(self, image: np.ndarray | None = None) -> LocalizeResult:
        with self._lock:  # cheap (no CNN): the ground-truth callback is serialised too
            return self._localize(image)

    def _localize(self, image: np.ndarray | None) -> LocalizeResult:
        pose = self.true_view_in_teacher(image)
        truth = None if pose is None else self.places.place_of(pose)
        if truth is None:
            return LocalizeResult(())
        top = truth
        n = len(self.places)
        # Draw both numbers every call so the stream does not depend on the outcome.
        u = float(self.rng.random())
        self.draws.append(u)
        fail = u < self.p_error
        other = int(self.rng.integers(max(n - 1, 1)))
        if fail and n > 1:
            top = other if other < truth else other + 1
        order = self.places.neighbours(top)[: self.top_n]
        w = 1.0 / np.arange(1, len(order) + 1)
        w /= w.sum()
        poses = [SE2(*self.places.poses[k]) for k in order.tolist()]
        if self.anchor == "view" and top == truth and pose is not None:
            poses[0] = pose
        return LocalizeResult(tuple(Hypothesis(p, float(s)) for p, s in zip(poses, w.tolist())))


class LearnedLocalizer:
    """The paper's learned localiser: the place classifier's top-N classes, scored by its
    softmax, or ``novel`` when the ORB/RANSAC check rejects the top class."""

    def __init__(
        self,
        places: PlaceClasses,
        classifier: PlaceNet,
        verifier: OrbVerifier | None,
        top_n: int = 5,
    ) -> None:
        if classifier.n_classes != len(places):
            raise ConnavError(
                f"the classifier knows {classifier.n_classes} places, the history has {len(places)}"
            )
        self.places = places
        self.classifier = classifier
        self.verifier = verifier
        self.top_n = top_n
        # OpenCV's algorithm objects (the verifier's ORB) may not be shared between threads;
        # the classifier (torch inference, eval mode) may, so only the check is serialised.
        self._verify_lock = threading.Lock()

    def localize(self, image: np.ndarray | None = None) -> LocalizeResult:
        if image is None:
            raise ConnavError("the learned localiser needs the query image")
        p = self.classifier.probabilities(image)[0]
        order = np.argsort(-p, kind="stable")[: self.top_n]
        if self.verifier is not None:
            with self._verify_lock:
                verified = self.verifier.verify(image, int(order[0]))
            if not verified:
                return LocalizeResult(())
        return LocalizeResult(
            tuple(Hypothesis(SE2(*self.places.poses[k]), float(p[k])) for k in order.tolist())
        )

    @staticmethod
    def train(
        images: np.ndarray,
        poses_xyyaw: np.ndarray,
        config: PlaceNetConfig | None = None,
        orb: OrbConfig | None = None,
        verify: bool = True,
    ) -> LearnedLocalizer:
        """Place classes of ``poses_xyyaw``, the classifier trained on ``images``, and the
        verifier over the same views."""
        places = PlaceClasses(poses_xyyaw)
        net = train_placenet(images, places.view_class, config or FROZEN_FAST)
        verifier = OrbVerifier(images, places.view_class, orb) if verify else None
        return LearnedLocalizer(places, net, verifier)


def learned_localizer(
    history: History,
    config: PlaceNetConfig | None = None,
    orb: OrbConfig | None = None,
) -> LearnedLocalizer:
    """The learned localiser of a teacher's history: trained once, then saved next to a
    history folder (``.connav/placenet-<key>.pt``, keyed by the config and the image files'
    hashes) and loaded from there; an in-memory history is trained every time. The default
    training is ``FROZEN_FAST`` (frozen backbone; the paper's 3e-5 × 5 epochs underfits a
    head trained from scratch, docs/transfer.md)."""
    cfg = config or FROZEN_FAST
    places = PlaceClasses(history.poses)
    path = None
    if history.folder is not None:
        h = hashlib.sha256(repr(cfg).encode())
        h.update(np.ascontiguousarray(history.poses).tobytes())
        history.hash_images_into(h)
        path = history.folder / ".connav" / f"placenet-{h.hexdigest()[:16]}.pt"
    if path is not None and path.is_file():
        net = load_placenet(path)
    else:
        net = train_placenet(history.rgb, places.view_class, cfg)
        if path is not None:
            path.parent.mkdir(exist_ok=True)
            net.save(path)
    return LearnedLocalizer(places, net, OrbVerifier(history.rgb, places.view_class, orb))
