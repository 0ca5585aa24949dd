"""The one-page report of ``jaxslide safety``: report.pdf (and the same page as report.png).

From safety.json (:func:`jaxslide.safety.run.run_safety`): a table of every event's fraction
with its bounds per gain set; the transient-limit exceedance over nominal speed × impact
angle for the first set; the transient and sliding-phase exceedances against speed and
against the impact angle, one line per set with its interval; and the tail of the
peak-force distribution, P(peak ≥ f), with the ISO/TS 15066 lower-leg limits. With
importance sampling the figures are the weighted estimates and their approximate intervals.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxslide.model.params import (ISO_LOWER_LEG_QUASI_STATIC_LIMIT,
                                   ISO_LOWER_LEG_TRANSIENT_LIMIT)

#: Events in the report's table, with their column titles.
TABLE_EVENTS = {"transient": "peak > 260 N", "quasi_static": "> 130 N over 0.5 s",
                "sliding": "> 130 N sliding", "bystander": "bystander hit",
                "hull": "hull contact", "frozen": "frozen > 1 s"}


def estimate(entry: dict, event: str) -> tuple[float, float, float]:
    """(fraction, lo, hi) of ``event`` in one result entry: the weighted estimate where the
    run used importance sampling, the plain fraction with its Clopper–Pearson bounds
    otherwise; NaN for an empty entry."""
    if entry.get("n", 0) == 0:
        return (float("nan"),) * 3
    if "weighted" in entry and "events" in entry["weighted"]:
        e = entry["weighted"]["events"][event]
        return e["estimate"], e["lo"], e["hi"]
    e = entry["events"][event]
    return e["fraction"], e["lo"], e["hi"]


def _cell(entry, event) -> str:
    p, lo, hi = estimate(entry, event)
    if np.isnan(p):
        return "-"
    return f"{p:.2e}\n[{lo:.1e}, {hi:.1e}]"


def _marginal(result: dict, part: str, event: str):
    rows = [estimate(e, event) for e in result["marginals"][part]]
    return np.array(rows, float).reshape(-1, 3)


def _errorbar(ax, x, rows, label, offset):
    p, lo, hi = rows.T
    ax.errorbar(np.asarray(x) + offset, p, yerr=[np.maximum(p - lo, 0), np.maximum(hi - p, 0)],
                marker="o", ms=3, capsize=2, lw=1, label=label)


def write_report(doc: dict, out) -> list[Path]:
    """Draw the page of ``doc`` (safety.json) into ``out``/report.pdf and report.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    labels = list(doc["results"])
    results = doc["results"]
    cfg = doc["config"]
    centres = cfg["centres"]
    fig = plt.figure(figsize=(16.5, 11.7))  # A3 landscape: one page
    grid = fig.add_gridspec(3, 3, height_ratios=[1.1, 1.0, 1.0], hspace=0.45, wspace=0.25)
    sampling = ("importance sampling (weighted estimates, approximate Korn–Graubard intervals)"
                if cfg["sampling"] == "importance" else
                f"plain sampling, exact Clopper–Pearson {cfg['confidence']:.0%} intervals")
    fig.suptitle(f"jaxslide safety: {cfg['count']:,} scenarios × {len(labels)} gain sets, "
                 f"{cfg['horizon']:g} s, {cfg['backend']} backend, {cfg['estimator']} "
                 f"estimator; {sampling}", fontsize=12)

    ax = fig.add_subplot(grid[0, :2])
    ax.axis("off")
    rows = [[lab] + [_cell(results[lab]["overall"], e) for e in TABLE_EVENTS]
            for lab in labels]
    table = ax.table(cellText=rows, colLabels=["gain set"] + list(TABLE_EVENTS.values()),
                     loc="center", cellLoc="center")
    table.auto_set_font_size(False)
    table.set_fontsize(9)
    table.scale(1.0, 2.6)
    ax.set_title("fraction of scenarios with each event [lower, upper bound]", fontsize=10)

    ax = fig.add_subplot(grid[0, 2])
    first = results[labels[0]]
    speeds, angles = centres.get("speed", []), centres.get("impact_angle", [])
    cells = np.array([estimate(e, "transient")[0] for e in first["speed_angle"]], float)
    if cells.size == len(speeds) * len(angles) and cells.size:
        image = ax.imshow(cells.reshape(len(speeds), len(angles)), origin="lower",
                          aspect="auto", cmap="magma_r", vmin=0.0)
        ax.set_xticks(range(len(angles)), [f"{a:.2f}" for a in angles], fontsize=8)
        ax.set_yticks(range(len(speeds)), [f"{v:.2f}" for v in speeds], fontsize=8)
        fig.colorbar(image, ax=ax, shrink=0.8)
    ax.set_xlabel("impact angle γ₀ [rad]")
    ax.set_ylabel("nominal speed [m/s]")
    ax.set_title(f"{labels[0]}: peak above 260 N", fontsize=10)

    for col, (event, title) in enumerate((("transient", "peak above 260 N"),
                                          ("sliding", "above 130 N while sliding"))):
        for row, (part, x, unit) in enumerate((("speed", speeds, "nominal speed [m/s]"),
                                               ("impact_angle", angles,
                                                "impact angle γ₀ [rad]"))):
            ax = fig.add_subplot(grid[1 + row, col])
            step = (np.ptp(x) / max(len(x) - 1, 1)) if len(x) > 1 else 0.1
            for k, lab in enumerate(labels):
                offset = (k - (len(labels) - 1) / 2) * 0.06 * step
                _errorbar(ax, x, _marginal(results[lab], part, event), lab, offset)
            ax.set_xlabel(unit)
            ax.set_ylabel("fraction")
            ax.set_ylim(bottom=0)
            ax.set_title(title, fontsize=10)
            ax.legend(fontsize=8)

    ax = fig.add_subplot(grid[1:, 2])
    for lab in labels:
        overall = results[lab]["overall"]
        if overall.get("n", 0) == 0:
            continue
        pf = overall["peak_force"]
        tail = (overall["weighted"]["peak_force_tail"] if "weighted" in overall
                else pf["tail"])
        edges = np.asarray(pf["edges"], float)
        tail = np.asarray(tail, float)[:edges.size]
        shown = tail > 0
        ax.step(edges[shown], tail[shown], where="post", label=lab)
    for limit, name in ((ISO_LOWER_LEG_QUASI_STATIC_LIMIT, "quasi-static"),
                        (ISO_LOWER_LEG_TRANSIENT_LIMIT, "transient")):
        ax.axvline(limit, color="grey", ls="--", lw=1)
        ax.text(limit, 1.0, f" {name} {limit:g} N", fontsize=8, va="top", rotation=90)
    ax.set_yscale("log")
    ax.set_xlabel("peak force f [N]")
    ax.set_ylabel("P(peak ≥ f)")
    ax.set_title("tail of the peak bumper force", fontsize=10)
    ax.legend(fontsize=8)

    paths = [out / "report.pdf", out / "report.png"]
    fig.savefig(paths[0])
    fig.savefig(paths[1], dpi=80)
    plt.close(fig)
    return paths
