"""Evaluation figures (matplotlib; importing ``csaot_dist.tracking.figures`` selects the Agg backend)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from csaot_dist.evaluate.tables import MapSummary, Table
from csaot_dist.tracking.figures import plt


def eval_bars(summaries: Sequence[MapSummary], title: str = "") -> plt.Figure:
    """EL (against each map's max EL) and CR per map, mean ± std bars."""
    names = [s.map for s in summaries]
    x = np.arange(len(names))
    fig, (ax_el, ax_cr) = plt.subplots(1, 2, figsize=(max(6.0, 1.6 * len(names) + 3), 4), constrained_layout=True)
    ax_el.bar(x, [s.el_mean for s in summaries], yerr=[s.el_std for s in summaries], capsize=4, color="tab:blue")
    ax_el.scatter(x, [s.max_length for s in summaries], marker="_", s=600, color="black", label="max EL", zorder=3)
    ax_cr.bar(x, [s.cr_mean for s in summaries], yerr=[s.cr_std for s in summaries], capsize=4, color="tab:orange")
    ax_el.set(ylabel="episode length", title="Episode length (EL)")
    ax_cr.set(ylabel="cumulative reward", title="Cumulative reward (CR)")
    ax_el.legend()
    for ax in (ax_el, ax_cr):
        ax.set_xticks(x, names, rotation=30, ha="right")
        ax.grid(alpha=0.3, axis="y")
    if title:
        fig.suptitle(title)
    return fig


def heatmap(table: Table, center: bool = False) -> plt.Figure:
    """The table's means as a heat map, each cell annotated with mean ± std.

    ``center``: a difference table, drawn with a diverging map symmetric about zero (sign = colour).
    """
    fig, ax = plt.subplots(figsize=(1.5 * len(table.cols) + 3, 0.7 * len(table.rows) + 2), constrained_layout=True)
    finite = table.mean[np.isfinite(table.mean)]
    if center:
        lim = float(np.abs(finite).max()) if finite.size and np.abs(finite).max() > 0 else 1.0
        im = ax.imshow(table.mean, cmap="RdBu", vmin=-lim, vmax=lim, aspect="auto")
    else:
        im = ax.imshow(table.mean, cmap="viridis", aspect="auto")
    fig.colorbar(im, ax=ax)
    ax.set_xticks(range(len(table.cols)), table.cols, rotation=30, ha="right")
    ax.set_yticks(range(len(table.rows)), table.rows)
    ax.set(xlabel="test map", ylabel=table.row_label, title=table.title)
    for i in range(len(table.rows)):
        for j in range(len(table.cols)):
            if np.isfinite(table.mean[i, j]):
                ax.text(
                    j,
                    i,
                    f"{table.mean[i, j]:.1f}\n±{table.std[i, j]:.1f}",
                    ha="center",
                    va="center",
                    fontsize=8,
                    bbox={"boxstyle": "round", "fc": "white", "alpha": 0.7, "lw": 0},
                )
    return fig


def binned_mean(points: Sequence[tuple[float, float]], edges: np.ndarray) -> np.ndarray:
    """Mean of the values whose step falls in each [edges[i], edges[i+1]) bin (the last bin closed);
    NaN where a bin is empty."""
    out = np.full(len(edges) - 1, np.nan)
    if not len(points):
        return out
    a = np.asarray(points, dtype=float)
    idx = np.clip(np.searchsorted(edges, a[:, 0], side="right") - 1, 0, len(edges) - 2)
    inside = (a[:, 0] >= edges[0]) & (a[:, 0] <= edges[-1])
    for i in range(len(out)):
        sel = inside & (idx == i)
        if sel.any():
            out[i] = a[sel, 1].mean()
    return out


def seed_curves(
    curves: dict[tuple[str, str], list[list[tuple[float, float]]]],
    max_el: dict[str, int],
    bins: int = 12,
    title: str = "EL during training (mean ± std over seeds)",
) -> plt.Figure:
    """One panel per training map: each method's EL against env steps, binned per seed, then the mean
    and std over seeds; ``curves[(method, map)]`` = one [(env_steps, EL), ...] list per seed."""
    maps = list(dict.fromkeys(m for _, m in curves))
    fig, axes = plt.subplots(
        1, len(maps), figsize=(max(6.5, 4 * len(maps)), 3.6), constrained_layout=True, squeeze=False
    )
    for ax, name in zip(axes[0], maps, strict=True):
        for (method, m), per_seed in curves.items():
            if m != name or not any(per_seed):
                continue
            top = max(p[0] for seed in per_seed for p in seed)
            edges = np.linspace(0, top, bins + 1)
            grid = np.array([binned_mean(seed, edges) for seed in per_seed])
            with warnings.catch_warnings():  # a bin no seed reached is NaN, and says so in the plot
                warnings.simplefilter("ignore", RuntimeWarning)
                mean, std = np.nanmean(grid, axis=0), np.nanstd(grid, axis=0)
            mid = (edges[:-1] + edges[1:]) / 2
            (line,) = ax.plot(mid, mean, label=f"{method} ({len(per_seed)} seeds)")
            ax.fill_between(mid, mean - std, mean + std, alpha=0.2, color=line.get_color())
        if name in max_el:
            ax.axhline(max_el[name], color="black", lw=0.8, ls="--", label="max EL")
        ax.set(title=name, xlabel="env steps", ylabel="episode length")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    return fig
