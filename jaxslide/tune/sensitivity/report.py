"""What the sensitivity study shows: the printed table, ``sensitivity.json``, the heat maps
per speed × impact angle and the elasticity bar chart."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from jaxslide.metrics import METRIC_UNITS
from jaxslide.tune.sensitivity.study import KEY_METRICS, jsonable


def display_kind(report: dict, metric: str, elasticity: bool = False) -> str:
    """Which sensitivity the plots and the table show for ``metric``: the secant for the
    piecewise-constant metrics (if it was computed), else the forward-mode derivative."""
    secant = "secant" in report["summary"] and metric in report["piecewise_constant_metrics"]
    if elasticity:
        return "secant_elasticity" if secant else "elasticity"
    return "secant" if secant else "derivative"


def check_entry(report: dict, metric: str, gain: str) -> dict | None:
    """The secant check of (metric, gain) (:mod:`~jaxslide.tune.sensitivity.secant_check`),
    None where the study computed no secants."""
    return (report.get("secant_check") or {}).get(metric, {}).get(gain)


def is_rough(report: dict, metric: str, gain: str) -> bool:
    """Whether the study flagged (metric, gain): derivative and secants disagree at some step
    up to the study's secant."""
    entry = check_entry(report, metric, gain)
    return bool(entry and entry["rough"])


def secant_unit(report: dict) -> str:
    """What the study's secant fractions are of, as text: "range" or "gain" (a study written
    before the secant scale existed: "range")."""
    return "the gain" if report["config"].get("secant_scale", "range") == "gain" else "range"


def agrees_up_to(report: dict, metric: str, gain: str) -> str:
    """The largest step at which derivative and secants agree, as text: a percentage of the
    gain's range (or of its value, :func:`secant_unit`), "-" without secants, "none" where
    they differ at the FD scale already."""
    entry = check_entry(report, metric, gain)
    if entry is None:
        return "-"
    return "none" if entry["agrees_up_to"] is None else f"{100 * entry['agrees_up_to']:.2g}%"


def plot_heatmaps(report: dict, out_dir: Path, metrics=KEY_METRICS) -> list[Path]:
    """``heatmap_<metric>.png``: mean ∂ metric / ∂ gain per speed × impact-angle cell, one
    panel per gain (diverging colours centred on 0; cells annotated; empty cells grey). A
    panel of a rough pair (:func:`is_rough`) is titled ROUGH with the step up to which its
    derivative holds, and framed in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid, gains = report["speed_angle"], report["gains"]
    counts = np.asarray(grid["count"])
    paths = []
    for metric in metrics:
        if metric not in report["metrics"]:
            continue
        kind = display_kind(report, metric)
        fig, axes = plt.subplots(1, len(gains), figsize=(3.6 * len(gains) + 0.5, 3.4),
                                 squeeze=False)
        for ax, gain in zip(axes[0], gains):
            z = np.asarray(grid[kind][metric][gain], float)
            z = np.where(counts > 0, z, np.nan)
            lim = np.nanmax(np.abs(z)) if np.isfinite(z).any() else 0.0
            lim = lim if lim > 0 else 1.0
            cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.85")
            im = ax.imshow(np.ma.masked_invalid(z), cmap=cmap, vmin=-lim, vmax=lim,
                           origin="lower", aspect="auto")
            for (i, j), v in np.ndenumerate(z):
                if np.isfinite(v):
                    ax.text(j, i, f"{v:.2g}", ha="center", va="center", fontsize=6)
            ax.set_xticks(range(len(grid["angle_labels"])))
            ax.set_xticklabels([lab.split(")")[0] + ")" for lab in grid["angle_labels"]],
                               rotation=45, ha="right", fontsize=6)
            ax.set_yticks(range(len(grid["speed_labels"])))
            ax.set_yticklabels(grid["speed_labels"], fontsize=7)
            ax.set_xlabel("impact angle γ₀ [rad]", fontsize=8)
            unit = f"{METRIC_UNITS.get(metric, '')}/{report['units']['gains'].get(gain, '')}"
            title = f"∂/∂ {gain} [{unit}]"
            if kind == "derivative" and is_rough(report, metric, gain):
                title += (f"\nROUGH: holds to {agrees_up_to(report, metric, gain)} of "
                          f"{secant_unit(report)}")
                for spine in ax.spines.values():
                    spine.set_edgecolor("red")
                    spine.set_linewidth(2.0)
            ax.set_title(title, fontsize=8, color="red" if "ROUGH" in title else "black")
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04).ax.tick_params(labelsize=6)
        axes[0][0].set_ylabel("nominal speed")
        how = ("secant ±{:.0%} of {}".format(report["config"]["secant_fraction"],
                                             secant_unit(report))
               if kind == "secant" else f"forward mode, {report['config']['mode']}")
        fig.suptitle(f"{metric}: mean sensitivity per speed × impact angle ({how})", fontsize=9)
        fig.tight_layout()
        path = out_dir / f"heatmap_{metric}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_bars(report: dict, out_dir: Path, metrics=KEY_METRICS) -> Path:
    """``bars.png``: mean elasticity ∂ log metric / ∂ log gain per gain, one panel per key
    metric, with standard-error bars; secants hatched //, rough pairs (:func:`is_rough`)
    cross-hatched with a red edge."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [m for m in metrics if m in report["metrics"]]
    gains = report["gains"]
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.4 * len(metrics), 3.2), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        kind = display_kind(report, metric, elasticity=True)
        stats = report["summary"][kind][metric]
        mean = np.array([stats[g]["mean"] for g in gains], float)
        err = np.array([stats[g]["std"] / math.sqrt(max(stats[g]["count"], 1)) for g in gains],
                       float)
        bars = ax.bar(range(len(gains)), np.nan_to_num(mean), yerr=np.nan_to_num(err),
                      color=[f"C{i}" for i in range(len(gains))], capsize=3,
                      hatch="//" if kind.startswith("secant") else None)
        if not kind.startswith("secant"):
            for bar, gain in zip(bars, gains):
                if is_rough(report, metric, gain):
                    bar.set_hatch("xx")
                    bar.set_edgecolor("red")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_xticks(range(len(gains)))
        ax.set_xticklabels(gains, rotation=30, ha="right", fontsize=7)
        ax.set_title(metric + (" (secant)" if kind.startswith("secant") else ""), fontsize=9)
    axes[0][0].set_ylabel("mean elasticity ∂ log m / ∂ log g")
    if report.get("secant_check"):
        fig.text(0.01, 0.01, "xx, red edge: rough (derivative and secant disagree below "
                 f"±{report['config']['secant_fraction']:.0%} of {secant_unit(report)})",
                 fontsize=7, color="red")
    fig.tight_layout()
    path = out_dir / "bars.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_table(report: dict, metrics=KEY_METRICS) -> str:
    """Key metrics × gains: mean forward-mode derivative, mean elasticity, mean secant
    derivative (±secant_fraction of the range or the gain) of the same metric, and for a
    smooth statistic the mean secant of its exact counterpart; the largest step (percentage
    of the gain's range or value, :func:`secant_unit`) at which derivative and secants
    agree, ``*`` for a rough pair; and the finite-difference agreement per mode (fraction of
    the sample within tolerance, median relative error)."""
    fd = report.get("finite_differences", {}).get("modes", {})
    modes = list(fd)
    metrics = [m for m in metrics if m in report["metrics"]]
    exact_of = {c: m for m, c in report.get("smooth_counterparts", {}).items()}
    wm = max([len("metric")] + [len(m) for m in metrics]) + 2
    wg = max([len("gain")] + [len(g) for g in report["gains"]]) + 2
    head = (f"{'metric':<{wm}}{'gain':<{wg}}{'dM/dg':>11}{'elasticity':>11}{'secant':>11}"
            f"{'exact sec.':>11}{'holds to':>10}"
            + "".join(f"{'FD ' + m + ' ok / med':>22}" for m in modes))
    lines = [head, "-" * len(head)]
    has_secant = "secant" in report["summary"]
    for metric in metrics:
        for gain in report["gains"]:
            d = report["summary"]["derivative"][metric][gain]["mean"]
            e = report["summary"]["elasticity"][metric][gain]["mean"]
            s = report["summary"]["secant"][metric][gain]["mean"] if has_secant else float("nan")
            exact = exact_of.get(metric)
            x = (report["summary"]["secant"][exact][gain]["mean"]
                 if has_secant and exact in report["summary"]["secant"] else float("nan"))
            flag = "*" if is_rough(report, metric, gain) else " "
            row = (f"{metric:<{wm}}{gain:<{wg}}{d:>11.3g}{e:>11.3g}{s:>11.3g}{x:>11.3g}"
                   f"{agrees_up_to(report, metric, gain):>9}{flag}")
            for m in modes:
                a = fd[m]["agreement"][metric][gain]
                cell = ("zero" if a["zero"] else
                        f"{a['fraction_within_tolerance']:.2f} / {a['median_relative_error']:.1e}")
                row += f"{cell:>22}"
            lines.append(row)
    return "\n".join(lines)


def write_study(report: dict, out_dir: str | Path, plots: bool = True) -> list[Path]:
    """Write ``sensitivity.json`` and (with ``plots``) the heat maps and the bar chart."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "sensitivity.json"
    path.write_text(json.dumps(jsonable(report), indent=1, allow_nan=False))
    paths = [path]
    if plots:
        paths += plot_heatmaps(report, out_dir)
        paths.append(plot_bars(report, out_dir))
    return paths
