"""Experiment A (SPEC §9): contact control at several speeds against a static person.

Qolo drives a linear DS towards an attractor 4.5 m ahead, straight at a braced adult
(80 kg) placed so the bumper is hit at γ ≈ π/6, at 0.5, 0.75, 1.0 and 1.25 m/s, with the
paper's gains (F_n = 45 N, M = 2 kg, λ_t = 0, λ_n = 0.5, ξ_max = 0.5 m/s, 200 Hz). Each
repetition jitters the impact angle, the speed, the person's stance and the bumper friction,
and draws new sensor noise.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import numpy as np

from jaxslide import grouping
from jaxslide.control.sliding_ds import CONTROLLERS
from jaxslide.geometry import BumperGeometry
from jaxslide.metrics import METRIC_NAMES
from jaxslide.model.scenarios import (BEHAVIOURS, PEDESTRIAN_BODY, PEDESTRIAN_TYPES, Scenarios,
                                      build_scenarios)
from jaxslide.simulate import SimConfig, SimParams, simulate

PAPER_SPEEDS = (0.5, 0.75, 1.0, 1.25)
PAPER_IMPACT_ANGLE = math.pi / 6
#: The linear DS's attractor, straight ahead of the start [m].
PAPER_ATTRACTOR_DISTANCE = 4.5

#: Table II of the paper: mean ± std contact force during sliding, per speed [N].
PAPER_TABLE_II = {0.5: (42.74, 6.18), 0.75: (48.04, 9.01), 1.0: (52.51, 9.07), 1.25: (51.64, 15.37)}
#: Transient time reported in the text: 1.06 ± 0.46 s below 1 m/s, 1.84 ± 0.75 s at 1.25 m/s.
PAPER_TRANSIENT = {0.5: (1.06, 0.46), 0.75: (1.06, 0.46), 1.0: (1.06, 0.46), 1.25: (1.84, 0.75)}

#: Jitter between repetitions (uniform ±): impact angle [rad], relative speed, stance.
ANGLE_JITTER = 0.05
SPEED_JITTER = 0.02
STANCE_JITTER = 0.2
FRICTION_RANGE = (0.25, 0.35)

TABLE_KEYS = ("controller", "estimator", "speed", "mean_force", "std_force", "peak_force",
              "transient_time", "progress", "frozen_time")


def paper_speed_scenarios(repetitions: int = 5, seed: int = 0,
                          speeds=PAPER_SPEEDS) -> Scenarios:
    """``len(speeds) × repetitions`` scenarios, speed-major (rows of one speed together)."""
    rng = np.random.default_rng(seed)
    n = len(speeds) * repetitions
    speed = np.repeat(np.asarray(speeds, float), repetitions)
    speed = speed * (1.0 + SPEED_JITTER * rng.uniform(-1, 1, n))
    angle = PAPER_IMPACT_ANGLE + ANGLE_JITTER * rng.uniform(-1, 1, n)
    return build_scenarios(
        speed=speed, angle=angle, behaviour=np.full(n, BEHAVIOURS.index("static")),
        ped_types=np.full((n, 1), PEDESTRIAN_TYPES.index("adult")),
        walk_velocity=np.zeros((n, 2)),
        jitter=STANCE_JITTER * rng.uniform(-1, 1, (n, 1)),
        friction=rng.uniform(*FRICTION_RANGE, n), offset=rng.normal(size=(n, 6)),
        keys=rng.integers(0, 2**32, (n, 2), dtype=np.uint32),
        attractor_distance=PAPER_ATTRACTOR_DISTANCE)


def result_label(controller: str, estimator: str) -> str:
    """Key of one run in ``results``: the controller, with ``/estimator`` unless ideal."""
    return controller if estimator == "ideal" else f"{controller}/{estimator}"


def run_paper_speeds(repetitions: int = 5, seed: int = 0, controllers=CONTROLLERS,
                     params: SimParams | None = None, config: SimConfig | None = None,
                     record: bool = False, estimators: dict | None = None):
    """Simulate every controller under every estimator on the same scenarios.

    estimators: name → weights (``SimParams.estimator``; None for ``ideal`` and ``raw``);
        default: ``config.estimator`` with ``params.estimator``.
    Returns (rows, results): one row per (estimator, controller, speed) with the mean ± std
    over the repetitions of each metric, and the raw :class:`SimResult` per
    :func:`result_label`.
    """
    params = params or SimParams()
    config = config or SimConfig(horizon=10.0)
    if record:
        config = dataclasses.replace(config, record=True)
    if estimators is None:
        estimators = {config.estimator: params.estimator}
    scenarios = paper_speed_scenarios(repetitions, seed)
    speeds = np.repeat(np.asarray(PAPER_SPEEDS), repetitions)
    rows, results = [], {}
    for estimator, weights in estimators.items():
        est_config = dataclasses.replace(config, estimator=estimator)
        for name in controllers:
            p = params.replace(controller=params.controller.replace(kind=name), estimator=weights)
            result = jax.device_get(simulate(p, scenarios, est_config))
            results[result_label(name, estimator)] = result
            rows += speed_rows(result.metrics, speeds, name, estimator)
    return rows, results


def speed_rows(m, speeds, controller: str, estimator: str) -> list[dict]:
    """One row per paper speed: mean and ``*_std`` over the repetitions of every metric, and
    Table II's ``std_force``. speeds: (N,) the design speed of each scenario [m/s]."""
    by_speed = grouping.by_levels("speed", speeds, PAPER_SPEEDS)
    rows = grouping.group_rows(by_speed, {k: np.asarray(getattr(m, k)).astype(float)
                                          for k in METRIC_NAMES},
                               std=True, count_key="repetitions")
    for row in rows:
        # Table II reports the mean force and the spread of the force *during sliding*:
        # pool the per-run means and per-run stds (law of total variance).
        sel = by_speed.mask(PAPER_SPEEDS.index(row["speed"]))
        means = np.asarray(m.mean_force)[sel].astype(float)
        stds = np.asarray(m.std_force)[sel].astype(float)
        row["std_force"] = float(np.sqrt(np.mean(stds**2) + means.var()))
    return [{"controller": controller, "estimator": estimator, **row} for row in rows]


def format_table(rows) -> str:
    """The paper-comparison table as text."""
    head = (f"{'controller':<11} {'estimator':<9} {'speed':>5} | {'sliding force [N]':>17} "
            f"{'paper':>14} | {'peak [N]':>8} | {'transient [s]':>13} {'paper':>11} | {'progress [m]':>12} | "
            f"{'frozen [s]':>10} | {'settled':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        pm, ps = PAPER_TABLE_II[r["speed"]]
        tm, ts = PAPER_TRANSIENT[r["speed"]]
        paper_f = f"{pm:.2f} ± {ps:.2f}" if r["controller"] == "sliding_ds" else ""
        paper_t = f"{tm:.2f} ± {ts:.2f}" if r["controller"] == "sliding_ds" else ""
        lines.append(
            f"{r['controller']:<11} {r.get('estimator', 'ideal'):<9} {r['speed']:>5.2f} | "
            f"{r['mean_force']:>8.2f} ± {r['std_force']:>6.2f} {paper_f:>14} | "
            f"{r['peak_force']:>8.1f} | {r['transient_time']:>6.2f} ± {r['transient_time_std']:>4.2f} "
            f"{paper_t:>11} | {r['progress']:>12.2f} | {r['frozen_time']:>10.2f} | "
            f"{r['settled']:>7.2f}")
    return "\n".join(lines)


def write_results(rows, out_dir: Path) -> Path:
    """``out_dir/results.json``: one row per (controller, speed), keys as in TABLE_KEYS plus
    the other metrics and their ``*_std`` over repetitions."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "results.json"
    path.write_text(json.dumps(rows, indent=2))
    return path


def plot_results(results, out_dir: Path, repetitions: int, controllers=None,
                 force_limit: float = 45.0, activation_force: float = 15.0,
                 radius: float = PEDESTRIAN_BODY["adult"]["radius"],
                 geometry: BumperGeometry = BumperGeometry()) -> list[Path]:
    """Write ``force_vs_time.png`` and ``paths.png``. Needs recorded trajectories.

    force_vs_time: contact force against time from onset, one row per controller and one
    column per speed (solid on the sensed bumper arc, dotted on the rigid hull), with F_n.
    paths: per speed, each controller's axle path, and at the first contact of its first
    repetition the bumper arc (the sensed semicircle of radius r_b at l ahead of the axle), the
    contact point and the pedestrian's legs, so that the contact is where the picture shows
    it (the axle runs r_b + l behind the bumper's front).
    controllers: the keys of ``results`` to draw (:func:`result_label`; default: all).
    """
    import matplotlib
    from matplotlib.patches import Circle

    from jaxslide.model.planar import ARC_HALF_WIDTH

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    controllers = tuple(controllers or results)
    out_dir.mkdir(parents=True, exist_ok=True)
    colors = {"sliding_ds": "tab:blue", "freeze": "tab:red", "none": "tab:gray",
              "admittance": "tab:green", "sliding_ds/lstm": "tab:purple",
              "sliding_ds/raw": "tab:olive", "sliding_ds/svr": "tab:cyan"}
    fig, axes = plt.subplots(len(controllers), len(PAPER_SPEEDS),
                             figsize=(3.6 * len(PAPER_SPEEDS), 2.4 * len(controllers) + 0.6),
                             sharex=True, sharey=True, squeeze=False)
    for row, name in enumerate(controllers):
        tr = results[name].trajectory
        c = colors.get(name, "k")
        for col, speed in enumerate(PAPER_SPEEDS):
            ax = axes[row, col]
            for rep in range(repetitions):
                i = col * repetitions + rep
                force = np.asarray(tr.ped_force[i])
                on_bumper = np.abs(np.asarray(tr.contact_angle[i])) < float(ARC_HALF_WIDTH)
                t = np.asarray(tr.time[i]) - results[name].metrics.onset_time[i]
                ax.plot(t, np.where(on_bumper, force, 0.0).sum(-1), color=c, lw=0.8,
                        alpha=0.8, label="bumper" if rep == 0 else None)
                hull = np.where(on_bumper, 0.0, force).sum(-1)
                hull[hull <= 0.0] = np.nan  # draw only where the hull is touched
                ax.plot(t, hull, color=c, lw=0.8, ls=":", alpha=0.8,
                        label="hull" if rep == 0 else None)
            ax.axhline(force_limit, color="k", ls="--", lw=0.8, label="F_n")
            ax.set_xlim(-0.2, 4.0)
            if row == 0:
                ax.set_title(f"{speed} m/s")
            if row == len(controllers) - 1:
                ax.set_xlabel("time from contact onset [s]")
            if col == 0:
                ax.set_ylabel(f"{name}\ncontact force [N]")
            if row == 0 and col == 0:
                ax.legend(fontsize=7)
    fig.tight_layout()
    force_path = out_dir / "force_vs_time.png"
    fig.savefig(force_path, dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(len(PAPER_SPEEDS), 1, figsize=(10, 2.1 * len(PAPER_SPEEDS)),
                             sharex=True, squeeze=False)
    for row, speed in enumerate(PAPER_SPEEDS):
        ax = axes[row, 0]
        for k, name in enumerate(controllers):
            tr = results[name].trajectory
            c = colors.get(name, "k")
            for rep in range(repetitions):
                i = row * repetitions + rep
                pose = np.asarray(tr.pose[i])
                ax.plot(pose[:, 0], pose[:, 1], color=c, lw=0.8,
                        label=f"axle ({name})" if rep == 0 else None)
            i = row * repetitions
            ped = np.asarray(tr.ped_position[i, :, 0])
            # Each controller's bumper where its first repetition ends; the first one's also
            # at its first contact, with the contact point and the legs there.
            _draw_bumper(ax, np.asarray(tr.pose[i, -1]), geometry, c, lw=0.8, alpha=0.6)
            if k == 0:
                ax.plot(ped[:, 0], ped[:, 1], color="tab:orange", lw=1.5, label="pedestrian")
                touched = np.flatnonzero(np.asarray(tr.ped_force[i, :, 0]) > activation_force)
                if touched.size:
                    j = touched[0]
                    pose = np.asarray(tr.pose[i, j])
                    centre = _draw_bumper(ax, pose, geometry, "k", lw=1.2, alpha=1.0)
                    gamma = float(tr.contact_angle[i, j, 0]) + pose[2]
                    ax.plot(*(centre + geometry.radius * np.array([np.cos(gamma),
                                                                   np.sin(gamma)])),
                            "ko", ms=3, label="contact point, bumper at first contact")
                    ax.add_patch(Circle(np.asarray(tr.ped_position[i, j, 0]), radius,
                                        fill=False, color="tab:orange", lw=0.8, ls="--"))
        ax.add_patch(Circle(ped[0], radius, fill=False, color="tab:orange", lw=0.8))
        ax.plot([PAPER_ATTRACTOR_DISTANCE], [0.0], "g*", ms=10, label="attractor")
        ax.set_aspect("equal")
        ax.set_ylim(-0.7, 0.8)
        ax.set_ylabel(f"{speed} m/s\ny [m]")
        if row == 0:
            ax.legend(fontsize=7, ncol=4, loc="upper left")
    axes[-1, 0].set_xlabel("x [m]  (black: bumper, contact point and legs (dashed) at first "
                           "contact; coloured arcs: each controller's bumper at the end)")
    fig.tight_layout()
    path_path = out_dir / "paths.png"
    fig.savefig(path_path, dpi=110)
    plt.close(fig)
    return [force_path, path_path]


def _draw_bumper(ax, pose, geometry: BumperGeometry, color, lw: float, alpha: float):
    """The sensed bumper (semicircle of radius r_b about the point l ahead of the axle, and
    its flat back) at robot pose (x, y, θ); returns the bumper centre (2,) in W."""
    from matplotlib.patches import Arc

    x, y, theta = pose
    centre = np.array([x, y]) + geometry.offset * np.array([np.cos(theta), np.sin(theta)])
    ax.add_patch(Arc(centre, 2 * geometry.radius, 2 * geometry.radius, angle=np.degrees(theta),
                     theta1=-90.0, theta2=90.0, color=color, lw=lw, alpha=alpha))
    side = geometry.radius * np.array([-np.sin(theta), np.cos(theta)])
    ax.plot(*np.stack([centre + side, centre - side], 1), color=color, lw=0.6 * lw, alpha=alpha)
    return centre
