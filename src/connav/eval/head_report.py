"""One house's figures of a target similarity, as ``connav head report`` prints them.

Three measures, each with its erased-object control, on one generated house:

- ``episodes``: the per-episode teacher histories (the drive of each scenario that
  ``proposed`` asks, 224 px): AUC of "the view shows the target", the fraction whose object
  map claims the target within 1 m of it (best cell there, with positive log-odds), the
  median error of the best cell, and with the target erased from every view: the same
  fraction, how often the map claims the target anywhere, and how often its arg-max still
  lies within 1 m (``connav.eval.object_map_eval``);
- ``tour``: the same on one teacher tour of the whole house (every target the tour sees);
- ``retrieval``: top-1 / top-5 of each target image among close-ups of all targets taken
  60–120° further round, at the gallery sizes of the robot camera (128 px) and the teacher's
  (224 px), by the head and, for comparison, by the backbone's cosine of pooled features; the
  control erases the object from the target image.

The maps use estimator ``bearing`` with the head's scores and the teacher map's settings
(``TEACHER_MAP_CONFIG``); retrieval by the head scores a gallery image by its best cell, and
again by its best block of ``BLOCK_CELLS`` cells a side.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

from connav.config import WorldConfig
from connav.data.episodes import SCENARIOS
from connav.errors import ConnavError
from connav.eval.object_map_eval import MapScore, evaluate_object_maps, evaluate_tour_maps
from connav.eval.retrieval import evaluate_retrievals
from connav.perception.cellhead import CellMatcher
from connav.world.houses import generate_house

MEASURES = ("episodes", "tour", "retrieval")
#: The gallery sizes of retrieval: the student's camera and the teacher's [px].
GALLERY_PX = (128, 224)
#: Retrieval by blocks: a gallery image scored by its best block of this many cells a side,
#: by gallery size [px] (chosen on the validation houses 2000-2001, ``docs/retrieval.md``: a
#: close-up's object spans most of a 224 px image's 7 x 7 cells, and a block reads it at
#: its scale).
BLOCK_CELLS = {128: 2, 224: 4}
#: The similarity the maps are built with: (estimator, similarity) of ``object_map_eval``.
HEAD_CONFIG = (("bearing", "head"),)


def _map_row(house: int, measure: str, scenario: str, score: MapScore) -> dict[str, Any]:
    s = score.summary()
    return {
        "house": house,
        "measure": measure,
        "scenario": scenario,
        "n": s["targets"],
        "auc": s["auc"],
        "within_1m": s["within_1m"],
        "median_error_m": s["median_error_m"],
        "within_1m_erased": s["within_1m_erased"],
        "claims_erased": s["claims_erased"],
        "within_1m_erased_argmax": s["within_1m_erased_argmax"],
    }


def check_measures(measures: Iterable[str]) -> tuple[str, ...]:
    """``measures`` as a tuple, or a ``ConnavError`` naming what is not one of ``MEASURES``."""
    chosen = tuple(measures)
    unknown = sorted(set(chosen) - set(MEASURES))
    if not chosen or unknown:
        raise ConnavError(
            f"measures must be some of {', '.join(MEASURES)}, got {', '.join(chosen) or 'none'}"
        )
    return chosen


def head_report(
    house: int,
    matcher: CellMatcher,
    targets: int = 0,
    measures: Iterable[str] = MEASURES,
    seed: int = 0,
    camera_px: int = 224,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """The rows of ``measures`` on house ``house`` (its first ``targets`` targets, 0: all;
    retrieval always takes every target, as its gallery)."""
    measures = check_measures(measures)
    say = progress or (lambda _: None)
    world = WorldConfig().with_camera_px(camera_px)
    scene = generate_house(house, world)
    ids = [o.id for o in scene.targets][: targets or None]
    rows: list[dict[str, Any]] = []
    if "episodes" in measures:
        for scenario in SCENARIOS:
            say(f"house {house}: {scenario} histories")
            (score,) = evaluate_object_maps(
                scene,
                matcher.backbone,
                seed,
                world,
                configs=HEAD_CONFIG,
                target_ids=ids,
                control=True,
                matcher=matcher,
                scenario=scenario,
            )
            rows.append(_map_row(house, "episodes", scenario, score))
    if "tour" in measures:
        say(f"house {house}: tour")
        (score,) = evaluate_tour_maps(
            scene, matcher, seed, world, configs=HEAD_CONFIG, target_ids=ids, control=True
        )
        rows.append(_map_row(house, "tour", "", score))
    if "retrieval" in measures:
        for px in GALLERY_PX:
            say(f"house {house}: retrieval, gallery {px} px")
            # (similarity, block side [cells]): the head by cells, by blocks; the cosine.
            readings = (("head", 1), ("head", BLOCK_CELLS[px]), ("cosine", 1))
            results = evaluate_retrievals(
                scene,
                matcher.backbone,
                seed,
                [matcher if sim == "head" else None for sim, _ in readings],
                world,
                control=True,
                gallery_px=px,
                pool=[pool for _, pool in readings],
            )
            for (similarity, pool), res in zip(readings, results):
                rows.append(
                    {
                        "house": house,
                        "measure": "retrieval",
                        "similarity": similarity,
                        "pool": pool,
                        "gallery_px": px,
                        "n": res.n_queries,
                        "top1": res.top1,
                        "top5": res.top5,
                        "erased_top1": res.erased_top1,
                    }
                )
    return rows


def _f(x: Any, digits: int = 2) -> str:
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def _reading(row: dict[str, Any]) -> str:
    if row["similarity"] != "head":
        return "image"
    k = row.get("pool", 1)
    return "cells" if k == 1 else f"blocks of {k} x {k}"


def markdown_tables(rows: Iterable[dict[str, Any]]) -> str:
    """The maps' rows and the retrieval rows as two markdown tables."""
    rows = list(rows)
    maps = [r for r in rows if r["measure"] != "retrieval"]
    ret = [r for r in rows if r["measure"] == "retrieval"]
    out: list[str] = []
    if maps:
        out += [
            "| house | trajectory | scenario | targets | AUC | claimed within 1 m "
            "| median error [m] | erased: claimed within 1 m | erased: claims anywhere "
            "| erased: arg-max within 1 m |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        out += [
            f"| {r['house']} | {r['measure']} | {r['scenario'] or '–'} | {r['n']} "
            f"| {_f(r['auc'], 3)} | {_f(r['within_1m'])} | {_f(r['median_error_m'])} "
            f"| {_f(r['within_1m_erased'])} | {_f(r['claims_erased'])} "
            f"| {_f(r['within_1m_erased_argmax'])} |"
            for r in maps
        ]
    if ret:
        if out:
            out.append("")
        out += [
            "| house | similarity | read by | gallery [px] | queries | top-1 | top-5 "
            "| top-1, object erased |",
            "|---|---|---|---|---|---|---|---|",
        ]
        out += [
            f"| {r['house']} | {r['similarity']} | {_reading(r)} | {r['gallery_px']} | {r['n']} "
            f"| {_f(r['top1'], 3)} | {_f(r['top5'], 3)} | {_f(r['erased_top1'], 3)} |"
            for r in ret
        ]
    return "\n".join(out) + "\n"
