"""The paper's Fig. 4 and Fig. 5 from a mountain-car results.json."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

REFERENCE_LINES = {
    "forward": ("forward policy", "tab:gray", ":"),
    "random": ("random policy", "tab:brown", ":"),
    "qlearning": ("Q-learning, 1e7 iterations", "tab:green", "--"),
    "optimum": ("optimum", "black", "-."),
}


def plot_learning_curves(results: dict[str, Any], out: Path) -> list[Path]:
    """Fig. 4 (against SONQL iterations) and Fig. 5 (against network updates) as PNGs."""
    methods: dict[str, Any] = results["methods"]
    sonql = {k: m for k, m in methods.items() if k.startswith("sonql_")}
    paths = []
    for axis, figure, label in (
        ("iterations", "fig4_iterations.png", "SONQL iterations"),
        ("updates", "fig5_updates.png", "network updates (samples back-propagated)"),
    ):
        fig, ax = plt.subplots(figsize=(8, 5))
        for m in sonql.values():
            curve = m["curve"]
            size = round(sum(m["db_size"]["final"]) / len(m["db_size"]["final"]))
            ax.plot(curve[axis], curve["mean"], label=f"SONQL, D ≈ {size}")
        for name, (text, color, style) in REFERENCE_LINES.items():
            if name in methods:
                ax.axhline(methods[name]["mean"], color=color, linestyle=style, label=text)
        ax.set_xscale("log" if axis == "updates" else "linear")
        ax.set_ylim(40, 200)
        ax.set_xlabel(label)
        ax.set_ylabel("average episode length (greedy, 500 random starts)")
        n = len(next(iter(sonql.values()))["per_trial"]) if sonql else 0
        ax.set_title(f"Mountain car: mean over {n} trials")
        ax.grid(alpha=0.3)
        ax.legend()
        path = out / figure
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths
