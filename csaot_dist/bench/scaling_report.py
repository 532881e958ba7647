"""The scaling curve's analysis and report: per-worker efficiency, where the curve bends, the table, the
CSV and the figure (``csaot bench scaling`` measures the points; its docstring says how to read them)."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any

from csaot_dist.methods import METHODS

CSV_FIELDS = [
    "setup",
    "nodes",
    "method",
    "workers",
    "raw_steps_per_s",
    "system_steps_per_s",
    "ratio",
    "efficiency",
    "raw_efficiency",
    "window_s",
    "nodes_used",
    "inference_frac",
    "env_frac",
    "transport_frac",
    "learner_busy",
    "policy_lag_median",
]


def efficiencies(points: dict[int, float]) -> dict[int, float]:
    """Per-worker efficiency of each point against the smallest worker count's per-worker rate."""
    if not points:
        return {}
    n0 = min(points)
    per = points[n0] / n0
    return {n: (r / (n * per) if per > 0 else float("nan")) for n, r in points.items()}


def bend(points: dict[int, float], threshold: float = 0.5) -> tuple[int | None, list[tuple[int, int, float]]]:
    """(N at which the curve bends, [(N_a, N_b, marginal gain per added worker from N_a to N_b, as a
    fraction of one worker's rate at the smallest N)]). The bend is N_a of the first step whose gain
    is below ``threshold``; None when the curve never bends in the measured range."""
    ns = sorted(points)
    if len(ns) < 2:
        return None, []
    per = points[ns[0]] / ns[0]
    gains = [(a, b, (points[b] - points[a]) / ((b - a) * per) if per > 0 else float("nan")) for a, b in zip(ns, ns[1:])]
    at = next((a for a, _, g in gains if g < threshold), None)
    return at, gains


def make_rows(
    raw: dict[int, float], local: dict[str, dict[int, dict]], cluster: dict[str, dict[int, dict]], nodes: int
) -> list[dict[str, Any]]:
    raw_eff = efficiencies(raw)
    rows = []
    for n in sorted(raw):
        rows.append(
            {
                "setup": "raw env",
                "nodes": 1,
                "method": "random",
                "workers": n,
                "raw_steps_per_s": raw[n],
                "system_steps_per_s": None,
                "ratio": 1.0,
                "efficiency": raw_eff[n],
                "raw_efficiency": raw_eff[n],
            }
        )
    for setup, table, nn in (("local Ray", local, 1), (f"{nodes}-node cluster", cluster, nodes)):
        for method, pts in table.items():
            base = local.get(method, {})  # cluster efficiency is against the local curve's first point
            ref = {
                **({min(base): base[min(base)]["system_steps_per_s"]} if base else {}),
                **{n: p["system_steps_per_s"] for n, p in pts.items()},
            }
            eff = efficiencies(ref)
            for n, p in sorted(pts.items()):
                r = p["system_steps_per_s"]
                rows.append(
                    {
                        "setup": setup,
                        "nodes": nn,
                        "method": method,
                        "workers": n,
                        "raw_steps_per_s": raw.get(n),
                        "system_steps_per_s": r,
                        "ratio": r / raw[n] if raw.get(n) else None,
                        "efficiency": eff.get(n),
                        "raw_efficiency": raw_eff.get(n),
                        **{k: p.get(k) for k in CSV_FIELDS if k in p and k != "system_steps_per_s"},
                    }
                )
    return rows


def _fmt(v: Any, spec: str = ".1f") -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return format(v, spec) if isinstance(v, (int, float)) else str(v)


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| setup | method | workers | raw steps/s | system steps/s | ratio | per-worker efficiency | "
        "worker time: inference / env / transport | learner CPU (cores busy) | nodes used | window s |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        split = "-"
        if r.get("inference_frac") is not None:
            split = " / ".join(
                f"{100 * r[k]:.0f} %" if r.get(k) is not None else "-"
                for k in ("inference_frac", "env_frac", "transport_frac")
            )
        system = r["system_steps_per_s"]
        lines.append(
            f"| {r['setup']} | {r['method']} | {r['workers']} | {_fmt(r['raw_steps_per_s'])} | "
            f"{_fmt(system) if system is not None else '-'} | {_fmt(r['ratio'], '.2f')} | "
            f"{_fmt(r['efficiency'], '.2f')} | {split} | {_fmt(r.get('learner_busy'), '.2f')} | "
            f"{_fmt(r.get('nodes_used'), 'd') if r['setup'] != 'raw env' else '-'} | "
            f"{_fmt(r.get('window_s'), '.0f')} |"
        )
    return "\n".join(lines)


def write_csv(rows: list[dict[str, Any]], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow(
                {
                    k: ("" if r.get(k) is None else (round(r[k], 4) if isinstance(r[k], float) else r[k]))
                    for k in CSV_FIELDS
                }
            )


def plot(
    raw: dict[int, float],
    local: dict[str, dict[int, dict]],
    cluster: dict[str, dict[int, dict]],
    nodes: int,
    path: Path,
    title: str,
) -> None:
    from csaot_dist.tracking.figures import plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    ns = sorted(raw)
    ax.plot(ns, [raw[n] for n in ns], "o-", color="tab:gray", label="raw env (random actions)")
    if ns:
        ax.plot(ns, [raw[ns[0]] / ns[0] * n for n in ns], ":", color="tab:gray", alpha=0.6, label="raw env, linear")
    colors = {"csaot": "tab:blue", "single": "tab:orange"}
    names = {n: m.label_with_learners for n, m in METHODS.items()}
    for method, pts in local.items():
        ms = sorted(pts)
        ax.plot(
            ms,
            [pts[n]["system_steps_per_s"] for n in ms],
            "s-",
            color=colors.get(method),
            label=f"{names.get(method, method)}, local Ray",
        )
    for method, pts in cluster.items():
        ms = sorted(pts)
        ax.plot(
            ms,
            [pts[n]["system_steps_per_s"] for n in ms],
            "*",
            markersize=15,
            color=colors.get(method),
            markeredgecolor="black",
            linestyle="none",
            label=f"{names.get(method, method)}, {nodes}-node cluster",
        )
    cores = os.cpu_count() or 1
    ax.axvline(cores, color="tab:red", linestyle="--", alpha=0.5, label=f"{cores} cores")
    ax.set_xlabel("rollout workers (raw env: processes)")
    ax.set_ylabel("env steps/s")
    ax.set_xticks(sorted(set(ns) | {n for p in [*local.values(), *cluster.values()] for n in p}))
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
