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


def spl_bytes_figure(summary: Sequence[Mapping[str, Any]], floor: str = "wo_merge") -> Figure:
    """Mean SPL against mean bytes down per episode (log x axis), one panel per scenario (in
    the order first met), one point per configuration with its 95 % interval as a bar (a legend names them);
    ``floor`` (no teacher, no bytes) is a dashed line with its interval as a band. ``summary`` rows: ``scenario``, ``config``, ``spl``, ``spl_ci_low``,
    ``spl_ci_high``, ``bytes_down`` (as :func:`connav.eval.applications.forms_summary`)."""
    scenarios = list(dict.fromkeys(str(r["scenario"]) for r in summary))
    n = max(1, len(scenarios))
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.0), squeeze=False, sharey=True)
    cmap = plt.get_cmap("viridis")
    configs = list(dict.fromkeys(str(r["config"]) for r in summary if r["config"] != floor))
    for ax, scenario in zip(axes[0], scenarios):
        rows = [r for r in summary if r["scenario"] == scenario]
        for r in rows:
            spl, lo, hi = float(r["spl"]), float(r["spl_ci_low"]), float(r["spl_ci_high"])
            if r["config"] == floor:
                ax.axhline(
                    spl,
                    color="0.45",
                    linestyle="--",
                    linewidth=1.4,
                    label=f"{floor} (no teacher, 0 bytes)",
                )
                ax.axhspan(lo, hi, color="0.45", alpha=0.12, linewidth=0)
                continue
            i = configs.index(str(r["config"]))
            colour = cmap(i / max(1, len(configs) - 1) * 0.8)
            x = max(float(r["bytes_down"]), 1.0)  # a log axis has no 0
            marker = "osD^v<>p"[i % 8]  # neighbours differ in shape as well as colour
            ax.errorbar(
                [x],
                [spl],
                yerr=[[spl - lo], [hi - spl]],
                fmt=marker,
                color=colour,
                capsize=4,
                label=str(r["config"]),
            )
        ax.set_xscale("log")
        ax.set_title(f"scenario {scenario}")
        ax.set_xlabel("bytes down per episode (mean, log scale)")
        ax.set_ylabel("SPL (mean, 95 % bootstrap interval)")
        ax.grid(alpha=0.3, which="both")
        if ax.get_lines():
            ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig
