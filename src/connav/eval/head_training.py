"""Training the per-cell head with its record: one function behind ``connav head train``.

The record (JSON, beside the weights) says what the weights were trained on and with which
settings, and what they reach on a validation house that is never trained on nor evaluated
for the docs' figures: the fraction of per-episode teacher histories, per scenario, whose
object map claims the target within 1 m of it — its best cell there, with positive log-odds
(``evaluate_object_maps``, estimator ``bearing``, the head's scores, the teacher's 224 px
camera).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from connav.config import WorldConfig
from connav.data.cellhead_data import CloseupSampleConfig, SampleConfig, cached_house_samples
from connav.data.episodes import SCENARIOS
from connav.errors import ConnavError, is_int
from connav.eval.calibration import reliability, score_pairs
from connav.eval.object_map_eval import evaluate_object_maps
from connav.mapping.object_map import TEACHER_MAP_CONFIG
from connav.perception.backbones import DEFAULT_BACKBONE, make_backbone
from connav.perception.cellhead import (
    CellHead,
    CellHeadConfig,
    CellMatcher,
    TrainConfig,
    stack_cell_heads,
    train_cell_head,
)
from connav.world.houses import generate_house

#: The validation houses of the head (and of the search's settings): never trained on. The
#: first measures the maps, the second the scores' reliability.
VALIDATION_HOUSE = 2000
RELIABILITY_HOUSE = 2001
VALIDATION_TARGETS = 40


def validation_figures(
    matcher: CellMatcher,
    house: int = VALIDATION_HOUSE,
    targets: int = VALIDATION_TARGETS,
    camera_px: int = 224,
    seed: int = 0,
) -> dict[str, Any]:
    """Maps claiming the target within 1 m, per scenario, on the house's first ``targets``
    targets."""
    world = WorldConfig().with_camera_px(camera_px)
    scene = generate_house(house, world)
    ids = [o.id for o in scene.targets][:targets]
    out: dict[str, Any] = {
        "house": house,
        "targets": len(ids),
        "camera_px": camera_px,
        "map": asdict(TEACHER_MAP_CONFIG),
    }
    for scenario in SCENARIOS:
        (score,) = evaluate_object_maps(
            scene,
            matcher.backbone,
            seed,
            world,
            configs=(("bearing", "head"),),
            target_ids=ids,
            control=False,
            matcher=matcher,
            scenario=scenario,
        )
        out[f"within_1m_{scenario}"] = round(float(score.summary()["within_1m"]), 4)
    return out


def train_and_record(
    out: Path,
    seeds: list[int],
    sample: SampleConfig,
    train: TrainConfig,
    cache: Path,
    head: CellHeadConfig | None = None,
    validate: bool = True,
    progress: Callable[[str], None] | None = None,
    closeups: CloseupSampleConfig | None = None,
    members: int = 1,
) -> dict[str, Any]:
    """Render (cached), train, validate, and write the weights and their record together;
    returns the record. ``members`` > 1 trains that many heads alike, with the training
    seeds ``train.seed``, ``train.seed + 1``, … and ships them stacked
    (``stack_cell_heads``: their logits averaged)."""
    if not is_int(members) or members < 1:
        raise ConnavError(f"members must be an integer >= 1, got {members!r}")
    if head is not None and head.members != 1:
        raise ConnavError("give the configuration of one member; members stacks them")
    if out.suffix != ".pt":
        raise ConnavError(f"the weights file must end in .pt, got {out}")
    if {VALIDATION_HOUSE, RELIABILITY_HOUSE} & set(seeds):
        raise ConnavError(
            f"houses {VALIDATION_HOUSE} and {RELIABILITY_HOUSE} are the validation houses: "
            "do not train on them"
        )
    say = progress or (lambda _: None)
    t0 = time.perf_counter()
    backbone = make_backbone(DEFAULT_BACKBONE)
    houses = cached_house_samples(
        seeds,
        backbone,
        cache,
        cfg=sample,
        progress=lambda s: say(f"house {s}: {time.perf_counter() - t0:.0f} s"),
        closeups=closeups,
    )
    t1 = time.perf_counter()
    trained = [
        train_cell_head(houses, dataclasses.replace(train, seed=train.seed + i), head)
        for i in range(members)
    ]
    model: CellHead = trained[0] if members == 1 else stack_cell_heads(trained)
    t2 = time.perf_counter()
    model.meta["seeds"] = list(seeds)
    model.meta["views_per_house"] = sample.views
    record: dict[str, Any] = {
        "seeds": list(seeds),
        "sample": asdict(sample),
        "closeups": None if closeups is None else asdict(closeups),
        "train": asdict(train),
        "members": members,
        "head": asdict(model.config),
        "samples_s": round(t1 - t0, 1),
        "training_s": round(t2 - t1, 1),
    }
    if validate:
        say("validating")
        record["validation"] = validation_figures(CellMatcher(backbone, model))
        (held_out,) = cached_house_samples([RELIABILITY_HOUSE], backbone, cache, cfg=sample)
        rows = {}
        for size in sorted(held_out.cells):
            scores, shows = score_pairs(model, held_out, size)
            # JSON has no infinity: the open ends of the first and last bins are null.
            rows[str(size)] = [
                {
                    k: (None if isinstance(v, float) and math.isinf(v) else v)
                    for k, v in asdict(b).items()
                }
                for b in reliability(scores, shows)
            ]
        record["reliability"] = {"house": RELIABILITY_HOUSE, "bins": rows}
    record = json.loads(json.dumps(record))  # as the JSON file will hold it (tuples: lists)
    model.meta["record"] = record
    out.parent.mkdir(parents=True, exist_ok=True)
    model.save(out, record)
    return record
