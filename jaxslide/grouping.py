"""Results grouped by condition: nominal speed, impact angle γ₀, pedestrian type, behaviour.

One :class:`Grouping` partitions a batch of N scenarios into B labelled bins; the tables of
``jaxslide simulate`` (behaviour × pedestrian), the tuner's report (per speed, per
pedestrian type), Experiment A (per paper speed) and the sensitivity study (all four
conditions, and speed × angle) are built from it with :func:`group_rows` (one row of means
per non-empty bin) or :func:`group_stats` (NaN-aware mean and std of an array per bin), and
printed with :func:`format_columns`.
Host-side NumPy: it runs on results, after the simulation.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

import numpy as np

from jaxslide.model.scenarios import BEHAVIOURS, PEDESTRIAN_TYPES, Scenarios

#: The groupings of :func:`condition_groupings`.
CONDITIONS = ("speed", "impact_angle", "pedestrian", "behaviour")
#: condition_groupings: impact-angle bins over the generator's range; speeds with at most
#: MAX_SPEED_LEVELS distinct values are grouped by value, otherwise into SPEED_BINS
#: equal-width bins.
ANGLE_BINS = 5
MAX_SPEED_LEVELS = 8
SPEED_BINS = 4
#: Decimals to which condition_groupings rounds speeds before taking distinct values.
SPEED_DECIMALS = 6


@dataclasses.dataclass(frozen=True)
class Grouping:
    """A partition of N scenarios into B bins.

    name: the condition (a row's key for the label);  labels: (B,) one per bin (a string,
    or the level itself, e.g. a speed [m/s]);  index: (N,) int, the bin of each scenario
    (-1: in no bin);  centres: (B,) numeric value of each bin, None for a category;
    parts: for :func:`cross`, the groupings crossed (a row then carries each one's label).
    """

    name: str
    labels: tuple
    index: np.ndarray
    centres: tuple | None = None
    parts: tuple = ()

    @property
    def size(self) -> int:
        return len(self.labels)

    def mask(self, b: int) -> np.ndarray:
        """(N,) bool: the scenarios of bin ``b``."""
        return self.index == b

    def row_labels(self, b: int) -> dict[str, Any]:
        """The label entries of bin ``b``'s row: {name: label}, one per crossed part."""
        if not self.parts:
            return {self.name: self.labels[b]}
        return dict(zip((p.name for p in self.parts), self.labels[b]))


def by_value(name: str, values, decimals: int, label: Callable[[Any], Any]) -> Grouping:
    """One bin per distinct value of ``values`` rounded to ``decimals`` (sorted ascending;
    the rounding is done in ``values``' own dtype), labelled ``label(level)``."""
    keys = np.round(np.asarray(values), decimals)
    levels = np.unique(keys)
    return Grouping(name, tuple(label(v) for v in levels), np.searchsorted(levels, keys),
                    tuple(levels.tolist()))


def by_levels(name: str, values, levels) -> Grouping:
    """One bin per given level, holding the scenarios whose value is close to it
    (``np.isclose``); labelled by the level itself."""
    values = np.asarray(values)
    index = np.full(values.shape, -1, int)
    for b, level in enumerate(levels):
        index[np.isclose(values, level)] = b
    return Grouping(name, tuple(levels), index, tuple(levels))


def bin_labels(edges, unit: str) -> list[str]:
    """``[a, b) unit`` for consecutive edges."""
    return [f"[{a:.2f}, {b:.2f}) {unit}" for a, b in zip(edges[:-1], edges[1:])]


def by_range(name: str, values, lo: float, hi: float, count: int, unit: str) -> Grouping:
    """``count`` equal-width bins over [lo, hi] (the top edge included; values outside go
    to the end bins)."""
    values = np.asarray(values, float)
    edges = np.linspace(lo, hi, count + 1)
    if hi <= lo:
        index = np.zeros(values.shape, int)
    else:
        index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, count - 1)
    return Grouping(name, tuple(bin_labels(edges, unit)), index,
                    tuple((0.5 * (edges[:-1] + edges[1:])).tolist()))


def by_category(name: str, codes, categories) -> Grouping:
    """One bin per category (every category, present or not); ``codes`` (N,) index it."""
    return Grouping(name, tuple(categories), np.asarray(codes).astype(int))


def by_pedestrian(scenarios: Scenarios) -> Grouping:
    """The type of pedestrian 0 (the one the robot is aimed at), over PEDESTRIAN_TYPES."""
    return by_category("pedestrian", np.asarray(scenarios.ped_type)[:, 0], PEDESTRIAN_TYPES)


def by_behaviour(scenarios: Scenarios) -> Grouping:
    """The pedestrians' behaviour, over BEHAVIOURS."""
    return by_category("behaviour", scenarios.behaviour, BEHAVIOURS)


def cross(*parts: Grouping) -> Grouping:
    """The product of groupings: bin (b_1, ..., b_k) in row-major order (the last part
    varies fastest); a scenario outside a bin of any part is in none."""
    index = np.zeros(parts[0].index.shape, int)
    outside = np.zeros(parts[0].index.shape, bool)
    labels: list = [()]
    for p in parts:
        index = index * p.size + p.index
        outside |= p.index < 0
        labels = [a + (b,) for a in labels for b in p.labels]
    return Grouping("×".join(p.name for p in parts), tuple(labels),
                    np.where(outside, -1, index), None, tuple(parts))


def condition_groupings(scenarios: Scenarios, angle_range=None) -> dict[str, Grouping]:
    """The four CONDITIONS of the sensitivity study.

    speed: the distinct nominal speeds (labels ``0.75 m/s``), or SPEED_BINS bins if there
    are more than MAX_SPEED_LEVELS;  impact_angle: ANGLE_BINS bins of the design angle γ₀
    over ``angle_range`` (the generator's range; default the batch's range);  pedestrian:
    the type of pedestrian 0;  behaviour: BEHAVIOURS. Every scenario is in exactly one bin
    of each.
    """
    speed = np.asarray(scenarios.nominal_speed, float)
    angle = np.asarray(scenarios.impact_angle, float)
    if np.unique(np.round(speed, SPEED_DECIMALS)).size <= MAX_SPEED_LEVELS:
        speeds = by_value("speed", speed, SPEED_DECIMALS, lambda v: f"{v:.2f} m/s")
    else:
        speeds = by_range("speed", speed, speed.min(), speed.max(), SPEED_BINS, "m/s")
    lo, hi = angle_range if angle_range is not None else (angle.min(), angle.max())
    return {"speed": speeds,
            "impact_angle": by_range("impact_angle", angle, lo, hi, ANGLE_BINS, "rad"),
            "pedestrian": by_pedestrian(scenarios), "behaviour": by_behaviour(scenarios)}


def group_rows(grouping: Grouping, columns: dict[str, Any], *, std: bool = False,
               count_key: str = "count") -> list[dict]:
    """One row per non-empty bin, in bin order: the bin's labels
    (:meth:`Grouping.row_labels`), the scenario count under ``count_key``, and the mean of
    each (N,) column over the bin (with ``std``, also ``<column>_std``). Each mean is taken
    in the column's own dtype: cast a column to float64 first for a float64 mean."""
    columns = {k: np.asarray(v) for k, v in columns.items()}
    rows = []
    for b in range(grouping.size):
        sel = grouping.mask(b)
        if not sel.any():
            continue
        row = {**grouping.row_labels(b), count_key: int(sel.sum())}
        for key, values in columns.items():
            row[key] = float(values[sel].mean())
            if std:
                row[f"{key}_std"] = float(values[sel].std())
        rows.append(row)
    return rows


def nan_stats(values, mask) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over the scenarios selected by ``mask`` (N,) of (N, ...) ``values``,
    leaving out NaNs (NaN where a bin has no finite value)."""
    sel = values[mask]
    finite = np.isfinite(sel)
    n = finite.sum(0)
    total = np.where(finite, sel, 0.0).sum(0)
    mean = np.where(n > 0, total / np.maximum(n, 1), np.nan)
    dev = np.where(finite, sel - mean, 0.0)
    std = np.where(n > 0, np.sqrt((dev ** 2).sum(0) / np.maximum(n, 1)), np.nan)
    return mean, std


def group_stats(values, grouping: Grouping) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B,) scenario counts and (B, ...) NaN-aware mean and std of (N, ...) float64
    ``values`` per bin (:func:`nan_stats`; empty bins NaN)."""
    values = np.asarray(values, float)
    counts, means, stds = [], [], []
    for b in range(grouping.size):
        mask = grouping.mask(b)
        counts.append(int(mask.sum()))
        mean, std = nan_stats(values, mask)
        means.append(mean)
        stds.append(std)
    return np.asarray(counts, int), np.stack(means, 0), np.stack(stds, 0)


def format_columns(rows: list[dict], columns) -> str:
    """A text table of ``rows``: one column per entry of ``columns`` (a key, or (key, unit)),
    each as wide as its full name; numbers with 3 decimals, units on a second header line."""
    columns = [(c, "") if isinstance(c, str) else c for c in columns]
    cells = [[f"{r[k]:.3f}" if isinstance(r[k], float) else str(r[k]) for k, _ in columns]
             for r in rows]
    widths = [max([len(k), len(f"[{u}]")] + [len(row[i]) for row in cells])
              for i, (k, u) in enumerate(columns)]
    lines = ["  ".join(k.rjust(w) for (k, _), w in zip(columns, widths)),
             "  ".join((f"[{u}]" if u else "").rjust(w) for (_, u), w in zip(columns, widths))]
    lines.append("-" * len(lines[0]))
    lines += ["  ".join(c.rjust(w) for c, w in zip(row, widths)) for row in cells]
    return "\n".join(lines)
