"""The results table every study prints: one row per method label (``csaot``, ``single-gt``, ``zero-action``,
``csaot (blind)``, ...), per map the EL mean with its 95 % CI, the full-length rate and the CR."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from csaot_dist.evaluate.statistics import bootstrap_ci
from csaot_dist.evaluate.tables import EpisodeResult, csv_text, full_length_rate, markdown_table, pm


def method_label(method: str, blind: bool = False) -> str:
    """A results-table row label: the method name (an MLflow ``method`` tag), `` (blind)`` for the blind control."""
    return f"{method} (blind)" if blind else method


@dataclass(frozen=True)
class ResultCell:
    episodes: int
    max_length: int
    el_mean: float
    el_lo: float
    el_hi: float
    full_length: float
    cr_mean: float
    cr_std: float


@dataclass
class ResultsTable:
    """Rows: method labels; per map: EL mean [95 % CI], full-length %, CR mean ± std."""

    maps: list[str]
    rows: dict[str, dict[str, ResultCell]]  # label -> map -> cell (maps a row has no episodes on are absent)
    title: str = "Results (EL mean [95 % bootstrap CI], full-length %, CR mean ± std)"

    def to_markdown(self) -> str:
        header = ["Method"] + [f"{m} {k}" for m in self.maps for k in ("EL [95 % CI]", "full-length", "CR")]
        out = []
        for label, cells in self.rows.items():
            row = [label]
            for m in self.maps:
                c = cells.get(m)
                if c is None:
                    row += ["–", "–", "–"]
                else:
                    row += [
                        f"{c.el_mean:.1f} [{c.el_lo:.1f}, {c.el_hi:.1f}] / {c.max_length}",
                        f"{c.full_length:.0%}",
                        pm(c.cr_mean, c.cr_std, 1),
                    ]
            out.append(row)
        return markdown_table(header, out, self.title)

    def to_csv(self) -> str:
        rows = [
            (
                label,
                m,
                c.episodes,
                c.max_length,
                f"{c.el_mean:.4f}",
                f"{c.el_lo:.4f}",
                f"{c.el_hi:.4f}",
                f"{c.full_length:.4f}",
                f"{c.cr_mean:.4f}",
                f"{c.cr_std:.4f}",
            )
            for label, cells in self.rows.items()
            for m in self.maps
            if (c := cells.get(m)) is not None
        ]
        return csv_text(
            (
                "method",
                "map",
                "episodes",
                "max_el",
                "el_mean",
                "el_ci_low",
                "el_ci_high",
                "full_length_rate",
                "cr_mean",
                "cr_std",
            ),
            rows,
        )


def results_table(
    rows: Mapping[str, Sequence[EpisodeResult]],
    maps: Sequence[str] | None = None,
    seed: int = 0,
    title: str | None = None,
) -> ResultsTable:
    """The results table of ``rows`` (label -> its evaluation episodes, any maps; pooled per map).
    ``maps``: the columns, in order (default: every map in the episodes, first seen first)."""
    if maps is None:
        maps = list(dict.fromkeys(e.map for eps in rows.values() for e in eps))
    table: dict[str, dict[str, ResultCell]] = {}
    for label, eps in rows.items():
        table[label] = {}
        for m in maps:
            here = [e for e in eps if e.map == m]
            if not here:
                continue
            el = np.array([e.length for e in here], float)
            cr = np.array([e.cumulative_reward for e in here], float)
            lo, hi = bootstrap_ci(el, seed=seed)
            table[label][m] = ResultCell(
                len(here),
                max(e.max_length for e in here),
                float(el.mean()),
                lo,
                hi,
                full_length_rate(here),
                float(cr.mean()),
                float(cr.std()),
            )
    out = ResultsTable(list(maps), table)
    if title is not None:
        out.title = title
    return out
