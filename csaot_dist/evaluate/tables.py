"""Result tables: summary statistics of evaluation episodes and their CSV / Markdown / heat-map forms.

A ``Table`` is a plain grid of numbers (rows × columns, mean and std per cell) so every artifact —
CSV for scripts, Markdown for people, heat map for the UI — comes from the same values.

The intervals and comparisons (bootstrap CIs, IQM, probability of improvement) are
``evaluate/statistics.py``, re-exported here. A ``ResultsTable`` has one row per method label (``csaot``, ``single-gt``, ``zero-action``,
``csaot (blind)``, ...) and per map the EL mean with its 95 % CI, the full-length rate and the CR.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from csaot_dist.evaluate.statistics import bootstrap_ci, iqm, iqm_ci, probability_of_improvement, seed_means_ci  # noqa: F401  (re-exported: the tables' statistics)

COLLISION_KINDS = ("mover", "static", "target")  # World's body kinds, as in the env's info["collided_with"]


@dataclass(frozen=True)
class EpisodeResult:
    """One evaluation episode. ``iou`` is the detection agent's mean IoU over the steps where the
    target was visible (None for SingleAgent, NaN when the target was never visible)."""

    map: str
    seed: int
    length: int
    cumulative_reward: float
    max_length: int
    collision: bool
    iou: float | None = None
    collided_with: str = ""  # the env's info["collided_with"] on the crash: mover, static, target ("+"-joined)

    @property
    def success(self) -> bool:
        """The paper's measure of a tracked episode: EL reached the map's max EL."""
        return self.length >= self.max_length


@dataclass(frozen=True)
class MapSummary:
    map: str
    episodes: int
    max_length: int
    el_mean: float
    el_std: float
    cr_mean: float
    cr_std: float
    success_rate: float
    collision_rate: float
    iou_mean: float | None  # None: the method has no detection agent
    el_ci: tuple[float, float] = (math.nan, math.nan)  # 95 % bootstrap CI of el_mean (bootstrap_ci)
    # The share of episodes that crashed into each kind of body (an episode touching two counts for both).
    collision_by: dict[str, float] = field(default_factory=dict)

    def metrics(self, prefix: str) -> dict[str, float]:
        """MLflow metrics under ``{prefix}/{map}/...`` (the names in docs/design.md, "Tracking")."""
        p = f"{prefix}/{self.map}"
        out = {
            f"{p}/episode_length_mean": self.el_mean,
            f"{p}/episode_length_std": self.el_std,
            f"{p}/cumulative_reward_mean": self.cr_mean,
            f"{p}/cumulative_reward_std": self.cr_std,
            f"{p}/success_rate": self.success_rate,
            f"{p}/collision_rate": self.collision_rate,
            f"{p}/episode_length_ci_low": self.el_ci[0],
            f"{p}/episode_length_ci_high": self.el_ci[1],
        }
        out.update({f"{p}/collision_rate_{kind}": v for kind, v in self.collision_by.items()})
        if self.iou_mean is not None:
            out[f"{p}/detection_iou_mean"] = self.iou_mean
        return out


def summarize(map_name: str, episodes: Sequence[EpisodeResult]) -> MapSummary:
    if not episodes:
        raise ValueError(f"no episodes to summarise for map {map_name!r}")
    el = np.array([e.length for e in episodes], float)
    cr = np.array([e.cumulative_reward for e in episodes], float)
    ious = [e.iou for e in episodes if e.iou is not None]
    iou_mean = None
    if ious:
        finite = [v for v in ious if not math.isnan(v)]
        iou_mean = float(np.mean(finite)) if finite else 0.0  # never visible: nothing was detected
    return MapSummary(
        map=map_name,
        episodes=len(episodes),
        max_length=max(e.max_length for e in episodes),
        el_mean=float(el.mean()),
        el_std=float(el.std()),
        cr_mean=float(cr.mean()),
        cr_std=float(cr.std()),
        success_rate=float(np.mean([e.success for e in episodes])),
        collision_rate=float(np.mean([e.collision for e in episodes])),
        iou_mean=iou_mean,
        el_ci=bootstrap_ci(el),
        collision_by=collision_by(episodes),
    )


def collision_by(episodes: Sequence[EpisodeResult]) -> dict[str, float]:
    """Per body kind, the share of episodes that crashed into one; empty where a crash's kind is unknown
    (episodes read from a CSV written before the env reported it), rather than counting those as none."""
    if any(e.collision and not e.collided_with for e in episodes):
        return {}
    return {k: float(np.mean([k in e.collided_with.split("+") for e in episodes])) for k in COLLISION_KINDS}


def full_length_rate(episodes: Sequence[EpisodeResult]) -> float:
    """The share of episodes that reached their map's max EL (the paper's "tracked")."""
    if not episodes:
        raise ValueError("no episodes")
    return float(np.mean([e.success for e in episodes]))


def pm(mean: float, std: float, digits: int = 2) -> str:
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]], title: str = "") -> str:
    lines = [f"**{title}**", ""] if title else []
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|")
    lines.extend("| " + " | ".join(r) + " |" for r in rows)
    return "\n".join(lines) + "\n"


def csv_text(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


_SUMMARY_COLS = (
    "map",
    "episodes",
    "max_el",
    "el_mean",
    "el_std",
    "cr_mean",
    "cr_std",
    "success_rate",
    "collision_rate",
    "detection_iou_mean",
    "el_ci_low",
    "el_ci_high",
    *(f"collision_rate_{k}" for k in COLLISION_KINDS),
)


def summary_csv(summaries: Sequence[MapSummary]) -> str:
    return csv_text(
        _SUMMARY_COLS,
        [
            (
                s.map,
                s.episodes,
                s.max_length,
                f"{s.el_mean:.4f}",
                f"{s.el_std:.4f}",
                f"{s.cr_mean:.4f}",
                f"{s.cr_std:.4f}",
                f"{s.success_rate:.4f}",
                f"{s.collision_rate:.4f}",
                "" if s.iou_mean is None else f"{s.iou_mean:.4f}",
                f"{s.el_ci[0]:.4f}",
                f"{s.el_ci[1]:.4f}",
                *(f"{s.collision_by[k]:.4f}" if k in s.collision_by else "" for k in COLLISION_KINDS),
            )
            for s in summaries
        ],
    )


def summary_markdown(summaries: Sequence[MapSummary], title: str = "") -> str:
    with_iou = any(s.iou_mean is not None for s in summaries)
    header = ["Map", "Episodes", "EL", "EL 95 % CI", "CR", "Full-length", "Collision (mover / static / target)"] + (
        ["Detection IoU"] if with_iou else []
    )
    rows = []
    for s in summaries:
        row = [
            s.map,
            str(s.episodes),
            f"{pm(s.el_mean, s.el_std, 1)} / {s.max_length}",
            f"[{s.el_ci[0]:.1f}, {s.el_ci[1]:.1f}]",
            pm(s.cr_mean, s.cr_std),
            f"{s.success_rate:.0%}",
            f"{s.collision_rate:.0%}" + collision_split(s),
        ]
        if with_iou:
            row.append("–" if s.iou_mean is None else f"{s.iou_mean:.3f}")
        rows.append(row)
    return markdown_table(header, rows, title)


def collision_split(s: MapSummary) -> str:
    """`` (a / b / c)``: the collision rate's share per body kind, empty without collisions or kinds (old CSVs)."""
    if s.collision_rate == 0 or not s.collision_by:
        return ""
    return " (" + " / ".join(f"{s.collision_by[k]:.0%}" for k in COLLISION_KINDS) + ")"


def episodes_csv(episodes: Sequence[EpisodeResult]) -> str:
    return csv_text(
        (
            "map",
            "seed",
            "episode_length",
            "max_el",
            "cumulative_reward",
            "collision",
            "success",
            "detection_iou",
            "collided_with",
        ),
        [
            (
                e.map,
                e.seed,
                e.length,
                e.max_length,
                f"{e.cumulative_reward:.4f}",
                int(e.collision),
                int(e.success),
                "" if e.iou is None else f"{e.iou:.4f}",
                e.collided_with,
            )
            for e in episodes
        ],
    )


def episodes_from_csv(text: str) -> list[EpisodeResult]:
    """The inverse of ``episodes_csv`` (e.g. an eval run's ``eval/episodes.csv`` artifact)."""
    out = []
    for r in csv.DictReader(io.StringIO(text)):
        out.append(
            EpisodeResult(
                map=r["map"],
                seed=int(r["seed"]),
                length=int(r["episode_length"]),
                cumulative_reward=float(r["cumulative_reward"]),
                max_length=int(r["max_el"]),
                collision=bool(int(r["collision"])),
                iou=None if r["detection_iou"] == "" else float(r["detection_iou"]),
                collided_with=r.get("collided_with", ""),  # absent from CSVs written before session 32
            )
        )
    return out


@dataclass
class Table:
    """A rows × columns grid of mean ± std (e.g. train map × test map). Missing cells are NaN."""

    title: str
    row_label: str
    rows: list[str]
    cols: list[str]
    mean: np.ndarray = field(repr=False)
    std: np.ndarray = field(repr=False)

    @classmethod
    def empty(cls, title: str, row_label: str, rows: Sequence[str], cols: Sequence[str]) -> Table:
        shape = (len(rows), len(cols))
        return cls(title, row_label, list(rows), list(cols), np.full(shape, np.nan), np.full(shape, np.nan))

    def set(self, row: str, col: str, mean: float, std: float) -> None:
        i, j = self.rows.index(row), self.cols.index(col)
        self.mean[i, j], self.std[i, j] = mean, std

    def filled(self) -> bool:
        return bool(np.isfinite(self.mean).all() and np.isfinite(self.std).all())

    def minus(self, other: Table, title: str) -> Table:
        """Cell-wise difference of means; the std of a difference of independent estimates."""
        if (self.rows, self.cols) != (other.rows, other.cols):
            raise ValueError(f"cannot subtract table {other.title!r} from {self.title!r}: different rows/columns")
        return Table(
            title,
            self.row_label,
            list(self.rows),
            list(self.cols),
            self.mean - other.mean,
            np.sqrt(self.std**2 + other.std**2),
        )

    def to_csv(self) -> str:
        """Wide CSV: one row per row key, ``{col}_mean`` and ``{col}_std`` columns."""
        header = [self.row_label] + [f"{c}_{k}" for c in self.cols for k in ("mean", "std")]
        rows = [
            [r] + [f"{v:.4f}" for j in range(len(self.cols)) for v in (self.mean[i, j], self.std[i, j])]
            for i, r in enumerate(self.rows)
        ]
        return csv_text(header, rows)

    def to_markdown(self, digits: int = 2) -> str:
        header = [f"{self.row_label} \\ test"] + self.cols
        rows = [
            [r]
            + [
                "–" if math.isnan(self.mean[i, j]) else pm(self.mean[i, j], self.std[i, j], digits)
                for j in range(len(self.cols))
            ]
            for i, r in enumerate(self.rows)
        ]
        return markdown_table(header, rows, self.title)
