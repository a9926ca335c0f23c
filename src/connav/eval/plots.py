"""The paper's figure: SPL per target, one curve per configuration, one panel per scenario.

As in the paper, each curve sorts its own targets by SPL (descending), so the curves compare
distributions, not targets. Plotting only: the numbers come from
:func:`connav.eval.report.config_label` and the rows of a results store.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure


def spl_per_target_figure(
    curves: Mapping[str, Mapping[str, Sequence[float]]], order: Sequence[str] | None = None
) -> Figure:
    """``curves[scenario][label]`` = the SPL of each target → a figure, one panel per scenario
    (in ``curves`` order), one line per label (``order``, default sorted). Lines of
    ``proposed`` configurations are coloured by their position in ``order``; the baselines
    (``wo_merge``, ``frontier``) are dashed grey and black."""
    scenarios = list(curves)
    labels = list(order) if order is not None else sorted({k for c in curves.values() for k in c})
    # One row of panels; more than three (both students' scenarios) go two to a row.
    n = max(1, len(scenarios))
    ncols = 2 if n > 3 else n
    nrows = -(-n // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 4.0 * nrows), squeeze=False)
    for ax in axes.ravel()[len(scenarios) :]:
        ax.set_visible(False)
    proposed = [lab for lab in labels if lab.startswith("proposed")]
    cmap = plt.get_cmap("viridis")
    style: dict[str, dict[str, Any]] = {
        "wo_merge": {"color": "0.45", "linestyle": "--"},
        "frontier": {"color": "black", "linestyle": ":"},
    }
    for i, lab in enumerate(proposed):
        style[lab] = {"color": cmap(i / max(1, len(proposed) - 1) * 0.9), "linestyle": "-"}
    for ax, scenario in zip(axes.ravel(), scenarios):
        for lab in labels:
            if lab not in curves[scenario]:
                continue
            spl = np.sort(np.asarray(curves[scenario][lab], dtype=float))[::-1]
            ax.plot(np.arange(1, len(spl) + 1), spl, label=lab, linewidth=1.6, **style.get(lab, {}))
        ax.set_title(f"scenario {scenario}")
        ax.set_xlabel("target (sorted by SPL, per curve)")
        ax.set_ylabel("SPL")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        if ax.get_lines():
            ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig


def episode_outcome_figure(outcome: Any, target_world_xy: np.ndarray) -> Figure:
    """The picture of one finished episode (an :class:`connav.eval.episode.EpisodeOutcome`):
    obstacle map, path and sub-goals, and the object map the planner read (for ``proposed``
    the merged primary channel), with the target (ground truth, ``target_world_xy`` [m],
    drawn for the reader only)."""
    from connav.viz import episode_figure

    st, tr, ep = outcome.student, outcome.trace, outcome.episode
    if outcome.method == "proposed":
        p = np.clip(st.primary(), 1e-4, 1 - 1e-4)
        values = np.log(p / (1 - p)).astype(np.float32)
    else:
        values = st.object_map.logodds()
    m = outcome.metrics
    return episode_figure(
        st.grid,
        st.occupancy.occupied,
        st.occupancy.free,
        values,
        np.array(tr.poses_own),
        np.array(tr.subgoals_own).reshape(-1, 2),
        ep.student_start.inverse().apply(np.asarray(target_world_xy, dtype=float)),
        f"target {ep.target_id} · {ep.scenario} · {outcome.method} · {tr.end_reason} · "
        f"SPL {m.spl:.2f}",
        getattr(getattr(st, "coverage", None), "swept", None),
    )
