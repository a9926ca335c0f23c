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
    fig, axes = plt.subplots(
        1, max(1, len(scenarios)), figsize=(5.2 * max(1, len(scenarios)), 4.0), squeeze=False
    )
    proposed = [lab for lab in labels if lab.startswith("proposed")]
    cmap = plt.get_cmap("viridis")
    style: dict[str, dict[str, Any]] = {
        "wo_merge": {"color": "0.45", "linestyle": "--"},
        "frontier": {"color": "black", "linestyle": ":"},
    }
    for i, lab in enumerate(proposed):
        style[lab] = {"color": cmap(i / max(1, len(proposed) - 1) * 0.9), "linestyle": "-"}
    for ax, scenario in zip(axes[0], scenarios):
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
