"""Where the target is, in words: the proxy's sentence (:func:`describe`), a tolerant reader
of such sentences and of hand-written ones (:func:`parse`), and the student's prior map of
what it read (:func:`prior`).

Offsets are in the frame of the view the student sent (REP 103): ``ahead_m`` along its x
(forward; negative: behind), ``left_m`` along its y (left; negative: right).

:func:`describe` writes, for up to :data:`MAX_GUESSES` peaks ``[x_m, y_m, p]`` in the teacher
frame and the view's pose there, e.g. ``Most likely 2.4 m ahead and 1.1 m to the left of the
view you sent (p 0.93). Second guess 5.1 m behind and 0.3 m to the right (p 0.71).`` —
distances rounded to 0.1 m (a part that rounds to 0.0 m is left out, unless both do),
probabilities to 0.01; no peak: :data:`NOT_SEEN`.

:func:`parse` reads any text (it never raises for a ``str``). The grammar, on the lower-cased
text:

* **sentences** end at ``.``, ``!``, ``?``, ``;`` or a line break (not at a decimal point);
  a sentence gives at most one guess per pair of directions, and a second distance along an
  axis already given starts a new guess ("2 m ahead or 3 m behind": two guesses);
* a **distance** is a number, optionally signed (``-2 m ahead`` is 2 m behind), with a unit
  ``m``, ``meter(s)``, ``metre(s)``, ``cm``, ``centimeter(s)``/``centimetre(s)``, ``ft``,
  ``foot``/``feet`` (metres when none is given, for digits only): ``3``, ``3.0``, ``.5``;
  ``2,5`` is a decimal comma (2.5) and ``1,250`` a thousands separator (1250: three digits
  after the comma); the words ``zero``…``twelve``, ``a``/``an`` (1) and ``half``/``half a``
  (0.5) count only with a unit. Distances over 1000 m are ignored;
* a **direction** is ``ahead``, ``straight ahead``, ``forward(s)``, ``in front`` (+x),
  ``behind``, ``back``, ``backward(s)`` (−x), ``left`` (+y), ``right`` (−y);
* a direction takes the distance **before** it, with at most three of the words ``to the
  your my on at of in towards toward you`` between ("1 m to the left"), else the first one
  **after** it with at most three of ``by about around roughly approximately approx some
  maybe perhaps is it at least most`` and commas or colons between ("straight ahead 4 m",
  "left: 0.5 m"); a distance serves one direction;
* ``about``, ``around``, ``roughly`` … before a distance are skipped ("about 3 m ahead");
* a **probability** ``p 0.9``, ``p=0.9``, ``p: 0.9``, ``probability (of) 0.9``, ``chance``/
  ``confidence``/``likelihood`` ``0.9``, or ``90%``/``90 percent`` goes to the guess being
  read (or the next one, if it comes first); outside [0, 1] it is ignored. Without one a guess
  has p = :data:`DEFAULT_P`.

A sentence with no direction that takes a distance gives no guess; so does text with no
recognisable direction.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from connav.geometry import SE2, GridSpec
from connav.transfer.messages import MAX_TEXT_CHARS

MAX_GUESSES = 4
DEFAULT_P = 0.75
MAX_DISTANCE_M = 1000.0
NOT_SEEN = "I have not seen the target."
NOT_RECOGNISED = "I do not recognise the view you sent."
_ORDINALS = ("Most likely", "Second guess", "Third guess", "Fourth guess")


@dataclass(frozen=True)
class Guess:
    """Where the target may be, in the frame of the view sent [m], with its probability."""

    ahead_m: float
    left_m: float
    p: float = DEFAULT_P

    def __post_init__(self) -> None:
        for name in ("ahead_m", "left_m", "p"):
            v = float(getattr(self, name))
            if not math.isfinite(v):
                raise ValueError(f"Guess.{name} must be finite, got {v!r}")
            object.__setattr__(self, name, v)
        if not 0.0 <= self.p <= 1.0:
            raise ValueError(f"Guess.p must be in [0, 1], got {self.p!r}")


# ---------------------------------------------------------------------------- describe
def _where(ahead_m: float, left_m: float) -> str:
    parts = []
    ahead, left = f"{abs(ahead_m):.1f}", f"{abs(left_m):.1f}"
    if ahead != "0.0":
        parts.append(f"{ahead} m {'ahead' if ahead_m > 0 else 'behind'}")
    if left != "0.0":
        parts.append(f"{left} m to the {'left' if left_m > 0 else 'right'}")
    return " and ".join(parts) or "0.0 m ahead"


def describe(peaks_xy_p: np.ndarray, view_pose: SE2) -> str:
    """The sentence for peaks ``(k, 3)`` ``[x_m, y_m, p]`` in the teacher frame (best first,
    ``k`` ≤ :data:`MAX_GUESSES`) seen from ``view_pose`` (the view's pose in the teacher
    frame); :data:`NOT_SEEN` for none. Raises ``ValueError`` for bad peaks or a sentence
    longer than :data:`MAX_TEXT_CHARS` (distances of kilometres)."""
    peaks = np.asarray(peaks_xy_p, dtype=np.float64)
    if peaks.size == 0:
        return NOT_SEEN
    if peaks.ndim != 2 or peaks.shape[1] != 3 or len(peaks) > MAX_GUESSES:
        raise ValueError(f"peaks must be (k, 3) [x_m, y_m, p] with k <= {MAX_GUESSES}")
    if not np.all(np.isfinite(peaks)) or np.any((peaks[:, 2] < 0) | (peaks[:, 2] > 1)):
        raise ValueError("peaks must be finite with p in [0, 1]")
    local = view_pose.inverse().apply(peaks[:, :2])
    sentences = []
    for i, ((ahead, left), p) in enumerate(zip(local.tolist(), peaks[:, 2].tolist())):
        tail = " of the view you sent" if i == 0 else ""
        sentences.append(f"{_ORDINALS[i]} {_where(ahead, left)}{tail} (p {p:.2f}).")
    text = " ".join(sentences)
    if len(text) > MAX_TEXT_CHARS:
        raise ValueError(f"the description has {len(text)} characters, over {MAX_TEXT_CHARS}")
    return text


# ---------------------------------------------------------------------------- parse
_WORD_NUMBERS = {
    "zero": 0.0, "one": 1.0, "two": 2.0, "three": 3.0, "four": 4.0, "five": 5.0, "six": 6.0,
    "seven": 7.0, "eight": 8.0, "nine": 9.0, "ten": 10.0, "eleven": 11.0, "twelve": 12.0,
    "a": 1.0, "an": 1.0, "half": 0.5, "half a": 0.5, "half an": 0.5,
}  # fmt: skip
_UNITS = {"m": 1.0, "cm": 0.01, "ft": 0.3048, "foot": 0.3048, "feet": 0.3048}
_DIRECTIONS = {
    "ahead": (0, 1.0), "straight ahead": (0, 1.0), "forward": (0, 1.0), "forwards": (0, 1.0),
    "in front": (0, 1.0), "behind": (0, -1.0), "back": (0, -1.0), "backward": (0, -1.0),
    "backwards": (0, -1.0), "left": (1, 1.0), "right": (1, -1.0),
}  # fmt: skip
_BEFORE_FILLERS = frozenset("to the your my on at of in towards toward you".split())
_AFTER_FILLERS = frozenset(
    "by about around roughly approximately approx some maybe perhaps is it at least most , :".split()
)
_MAX_FILLERS = 3

_DIGITS = r"[0-9]{1,3}(?:,[0-9]{3})+(?:\.[0-9]+)?|[0-9]+(?:[.,][0-9]+)?|\.[0-9]+"
_UNIT = r"m|met(?:er|re)s?|cm|centimet(?:er|re)s?|ft|foot|feet"
_TOKEN = re.compile(
    r"(?P<prob>\b(?:p|prob(?:ability)?|chance|confidence|likelihood)\b\s*(?:[=:]|of\b|is\b)?\s*"
    rf"(?P<pval>{_DIGITS})(?P<ppct>\s*(?:%|percent\b|per\s+cent\b))?)"
    rf"|(?P<pct>(?<![\w.,])(?P<pctval>{_DIGITS})\s*(?:%|percent\b|per\s+cent\b))"
    rf"|(?P<dist>(?<![\w.,])(?P<sign>-)?(?P<num>{_DIGITS}"
    r"|\b(?:half\s+an?|zero|one|two|three|four|five|six|seven|eight|nine|ten|eleven|twelve"
    r"|an?|half)\b)"
    rf"(?:\s*(?P<unit>\b(?:{_UNIT})\b|(?<=[0-9])(?:{_UNIT})\b))?)"
    r"|(?P<dir>\b(?:straight\s+ahead|ahead|forwards?|in\s+front|behind|backwards?|back|left"
    r"|right)\b)"
    r"|(?P<end>[.!?;\n])"
    r"|(?P<word>[a-z]+|[,:])",
    re.ASCII,
)


def _number(raw: str) -> float:
    if re.fullmatch(r"[0-9]{1,3}(?:,[0-9]{3})+(?:\.[0-9]+)?", raw):
        return float(raw.replace(",", ""))
    return float(raw.replace(",", "."))


def _unit_scale(unit: str) -> float:
    if unit.startswith("c"):
        return 0.01
    if unit.startswith("me"):
        return 1.0
    return _UNITS[unit]


@dataclass(frozen=True)
class _Token:
    kind: str  # "dist", "dir", "prob", "end", "word"
    text: str
    value: float = 0.0  # dist: metres (signed); prob: p
    axis: int = 0  # dir
    sign: float = 1.0  # dir


def _tokens(text: str) -> list[_Token]:
    out: list[_Token] = []
    for m in _TOKEN.finditer(text.lower()):
        if m.group("prob") is not None or m.group("pct") is not None:
            raw = m.group("pval") if m.group("prob") is not None else m.group("pctval")
            p = _number(raw)
            if m.group("pct") is not None or m.group("ppct"):
                p /= 100.0
            out.append(_Token("prob", m.group(0), p))
        elif m.group("dist") is not None:
            num, unit = m.group("num"), m.group("unit")
            if num[0].isalpha():
                if unit is None:  # "a", "one" … are numbers only with a unit
                    out.append(_Token("word", num))
                    continue
                value = _WORD_NUMBERS[" ".join(num.split())]
            else:
                value = _number(num)
            value *= _unit_scale(unit) if unit else 1.0
            if m.group("sign"):
                value = -value
            out.append(_Token("dist", m.group(0), value))
        elif m.group("dir") is not None:
            axis, sign = _DIRECTIONS[" ".join(m.group("dir").split())]
            out.append(_Token("dir", m.group(0), axis=axis, sign=sign))
        elif m.group("end") is not None:
            out.append(_Token("end", m.group(0)))
        else:
            out.append(_Token("word", m.group(0)))
    return out


def _partner(sentence: list[_Token], i: int, used: set[int]) -> int | None:
    """The distance a direction at ``i`` takes: the one before it, else the one after."""
    for step, fillers in ((-1, _BEFORE_FILLERS), (1, _AFTER_FILLERS)):
        j, skipped = i + step, 0
        while 0 <= j < len(sentence):
            t = sentence[j]
            if t.kind == "dist":
                if j not in used:
                    return j
                break
            if t.kind != "word" or t.text not in fillers or skipped == _MAX_FILLERS:
                break
            j += step
            skipped += 1
    return None


def _sentence_guesses(sentence: list[_Token]) -> list[Guess]:
    guesses: list[Guess] = []
    offset: list[float | None] = [None, None]
    p: float | None = None
    pending_p: float | None = None
    used: set[int] = set()

    def close() -> None:
        nonlocal offset, p
        if offset != [None, None]:
            guesses.append(Guess(offset[0] or 0.0, offset[1] or 0.0, DEFAULT_P if p is None else p))
        offset, p = [None, None], None

    for i, t in enumerate(sentence):
        if t.kind == "prob" and 0.0 <= t.value <= 1.0:
            if offset == [None, None]:
                pending_p = t.value
            elif p is None:
                p = t.value
        elif t.kind == "dir":
            j = _partner(sentence, i, used)
            if j is None:
                continue
            used.add(j)
            metres = sentence[j].value
            if not (math.isfinite(metres) and abs(metres) <= MAX_DISTANCE_M):
                continue
            if offset[t.axis] is not None:
                close()
            if offset == [None, None] and pending_p is not None:
                p, pending_p = pending_p, None
            offset[t.axis] = t.sign * metres
    close()
    return guesses


def parse(text: str) -> list[Guess]:
    """The guesses in ``text`` (see the module's docstring); never raises for a ``str``."""
    if not isinstance(text, str):
        raise TypeError(f"parse needs text, got {type(text).__name__}")
    guesses: list[Guess] = []
    sentence: list[_Token] = []
    for t in [*_tokens(text), _Token("end", "")]:
        if t.kind == "end":
            guesses.extend(_sentence_guesses(sentence))
            sentence = []
        else:
            sentence.append(t)
    return guesses


# ---------------------------------------------------------------------------- prior
def prior(
    guesses: Sequence[Guess], view_pose_own: SE2, grid: GridSpec, sigma_m: float = 0.5
) -> np.ndarray:
    """The guesses as a ``grid.shape`` float32 map in the student's own frame: each an
    isotropic Gaussian of peak ``p`` and ``sigma_m`` at ``view_pose_own.apply((ahead, left))``
    (``view_pose_own``: where the student took the view it sent, in its own frame), the
    maximum over guesses; 0 with none."""
    if not (math.isfinite(sigma_m) and sigma_m > 0):
        raise ValueError(f"sigma_m must be finite and > 0, got {sigma_m!r}")
    out = np.zeros(grid.shape, dtype=np.float32)
    if not guesses:
        return out
    local = np.array([[g.ahead_m, g.left_m] for g in guesses], dtype=np.float64)
    p = np.array([g.p for g in guesses], dtype=np.float64)
    centres = view_pose_own.apply(local)  # (G, 2) in the student's frame
    xs = grid.origin_x_m + (np.arange(grid.cols) + 0.5) * grid.resolution_m
    ys = grid.origin_y_m + (np.arange(grid.rows) + 0.5) * grid.resolution_m
    # Separable: exp(-(dx² + dy²) / 2σ²) = exp(-dx² / 2σ²) · exp(-dy² / 2σ²), per guess.
    gx = np.exp(-((xs[None, :] - centres[:, :1]) ** 2) / (2 * sigma_m**2))  # (G, cols)
    gy = np.exp(-((ys[None, :] - centres[:, 1:]) ** 2) / (2 * sigma_m**2))  # (G, rows)
    for k in range(len(guesses)):  # one vectorised outer product a guess
        np.maximum(out, (p[k] * gy[k][:, None] * gx[k][None, :]).astype(np.float32), out=out)
    return out
