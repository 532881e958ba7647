"""Figures logged to MLflow (matplotlib, headless Agg backend)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    if len(y) < window or window <= 1:
        return y
    k = np.ones(window) / window
    return np.convolve(y, k, mode="valid")


def learning_curves(history: Mapping[str, Sequence[tuple[int, float, float]]], title: str = "") -> plt.Figure:
    """EL and CR against env steps, one line per map; ``history[map]`` = [(step, EL, CR), ...]."""
    fig, (ax_el, ax_cr) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for name, rows in sorted(history.items()):
        if not rows:
            continue
        a = np.asarray(rows, dtype=float)
        w = max(1, len(a) // 20)
        steps = a[w - 1 :, 0] if len(a) >= w else a[:, 0]
        ax_el.plot(steps, _smooth(a[:, 1], w), label=name)
        ax_cr.plot(steps, _smooth(a[:, 2], w), label=name)
    ax_el.set(xlabel="env steps", ylabel="episode length", title="Episode length (EL)")
    ax_cr.set(xlabel="env steps", ylabel="cumulative reward", title="Cumulative reward (CR)")
    for ax in (ax_el, ax_cr):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    if title:
        fig.suptitle(title)
    return fig
