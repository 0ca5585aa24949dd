"""Experiment B (SPEC §9; the paper's "Evaluation with Integrated Obstacle Avoidance"): the
sliding DS behind two high-level modes, on the same crowd scenarios.

Qolo drives at 0.65 m/s towards an attractor 7 m ahead through the crowd family
(:func:`jaxslide.model.scenarios.build_crowd_scenarios`, ``configs/crowd.toml``: 8
pedestrians: the target, the screen it hides behind, crossers, counter-flowing walkers and
standing bystanders). Every scenario has the adversary (``adversary_fraction = 1``): hidden
behind the screen and invisible to both planners, it steps out into the bumper, so that the
contact is the sliding DS's to handle. The two methods (:data:`METHODS`):

- ``mds``: autonomous modulated DS (planner ``modulated_ds``), F_n = 45 N;
- ``vo``: velocity-obstacle driver assist (planner ``vo_assist``; the operator's command is a
  constant heading towards the attractor at 0.65 m/s), F_n = 30 N;

both with the paper's other gains (:data:`jaxslide_runtime.qolo.PAPER_GAINS`: M = 2 kg,
λ_t = 0, λ_n = 0.5, F_a = 15 N, ξ_max = 0.5 m/s) and each planner's default parameters.
Each method's run is one run config (:func:`method_source`), read through the same validated
boundary as a config file (:func:`jaxslide.config.run_config_from_dict`) and written as a run
folder (``DIR/runs/<method>/config.json``) that ``jaxslide render`` re-simulates.

The paper's numbers (:data:`PAPER`) are not self-consistent: see :data:`COMPARISON`.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jaxslide_runtime import qolo

from jaxslide.config import run_config_from_dict
from jaxslide.config.run import RunConfig
from jaxslide.control.modulated_ds import ModulatedDS, modulated_velocity, pedestrian_obstacles
from jaxslide.control.planner import PlannerView
from jaxslide.control.velocity_obstacle import VOAssist
from jaxslide.metrics import METRIC_NAMES
from jaxslide.model.scenarios import Scenarios, crowd_roles, generate_scenarios
from jaxslide.simulate import SimResult, simulate
from jaxslide.stages import get_planner
from jaxslide.validate import ConfigError

#: The paper's safe operational speed |ξ̇_u| of both modes [m/s].
PAPER_SPEED = 0.65
#: Repetitions per method (the paper recorded three tests per method) and the horizon [s]:
#: 7 m at 0.65 m/s is 10.8 s, plus the sliding around the adversary.
DEFAULT_REPETITIONS = 16
DEFAULT_HORIZON = 16.0
#: Frames per second of the animation (a 16 s run: 160 frames).
DEFAULT_GIF_FPS = 10
#: The "safe" sliding force of the paper: 50 % of the lower-leg pain threshold (130 N) [N].
SAFE_SLIDING_FORCE = 65.0
#: Instants marked on the path plot, relative to the example's contact onset [s] (and t = 0).
PATH_INSTANTS = (-1.5, 0.0, 2.0)
#: Grid of the modulated field on the path plot: points along x and along y.
FIELD_GRID = (90, 40)
#: The animation's view reaches this far to either side of the robot's path [m].
ANIMATION_HALF_WIDTH = 2.5


@dataclasses.dataclass(frozen=True)
class Method:
    """One high-level mode of the experiment.

    key: short name (results.json, file names);  label: what it is in the paper's words
    planner: the planner stage (:data:`jaxslide.stages.PLANNERS`);  force_limit: F_n [N]
    planner_params: the planner's parameters (its defaults)
    """

    key: str
    label: str
    planner: str
    force_limit: float
    planner_params: Any


METHODS = {
    "mds": Method("mds", "autonomous modulated DS", "modulated_ds", 45.0, ModulatedDS()),
    "vo": Method("vo", "velocity-obstacle driver assist", "vo_assist", 30.0, VOAssist()),
}

#: The crowd family of ``configs/crowd.toml`` with the adversary in every scenario (count and
#: seed come from the command line). tests/test_paper_crowd.py checks it against that file.
CROWD_SCENARIOS = {
    "family": "crowd",
    "speeds": [PAPER_SPEED],
    "impact_angle_range": [-1.0, 1.0],
    "pedestrian_types": ["adult", "child"],
    "pedestrian_weights": [0.8, 0.2],
    "walking_speed_range": [0.6, 1.3],
    "adversarial_step_speed": 2.0,
    "crowd_size": 7,
    "adversary_fraction": 1.0,
    "contact_distance_range": [2.0, 3.5],
    "attractor_distance": 7.0,
    "friction_range": [0.2, 0.4],
    "jitter": 0.1,
}

#: The paper's numbers for Experiment B, per method: mean ± std [N]. ``figure``: the captions
#: of Fig. exp_sample (one example run each, with its F_n); ``table_ii``: Table II's "Control
#: Type" rows; ``force_error``: the text. Method-independent: tests per method, the speeds,
#: and the qualitative findings.
PAPER = {
    "mds": {"force_limit": 45.0, "sliding_force_figure": [49.18, 11.97],
            "sliding_force_table_ii": [54.57, 5.63], "force_error": [9.5, 5.6]},
    "vo": {"force_limit": 30.0, "sliding_force_figure": [25.88, 8.90],
           "sliding_force_table_ii": [46.08, 6.97], "force_error": [1.0, 6.9]},
    "tests_per_method": 3,
    "speed": PAPER_SPEED,
    "max_contact_speed": 0.5,
    "bystander_contacts": 0,
    "path_deviation": "VO deviates further from the linear path; MDS stays closer to it",
}

#: Which of the paper's inconsistent numbers the sliding force is compared with, and why.
COMPARISON = (
    "The sliding force is compared with the figure captions (MDS 49.18 ± 11.97 N at "
    "F_n = 45 N, VO 25.88 ± 8.90 N at F_n = 30 N): they state the F_n they ran with, which "
    "is the F_n of this experiment. Table II's rows (MDS 54.57 ± 5.63, VO 46.08 ± 6.97 N) and "
    "the text's force errors (MDS 9.5 ± 5.6, VO 1.0 ± 6.9 N) are one consistent set only "
    "against F_n = 45 N for both modes (54.57 - 45 = 9.57, 46.08 - 45 = 1.08, with the same "
    "std): against the VO run's stated F_n = 30 N the Table II row would be a +16 N error. "
    "The force errors are reported against each method's own F_n and shown beside both the "
    "text's values and those implied by the figures (MDS +4.18 N, VO -4.12 N).")


def figure_force_error(method: str) -> float:
    """The force error the paper's figure caption implies: its mean minus its F_n [N]."""
    return PAPER[method]["sliding_force_figure"][0] - PAPER[method]["force_limit"]


def planner_table(params) -> dict[str, float]:
    """The [planner] table of a planner's parameter pytree: its non-static fields."""
    return {f.name: float(getattr(params, f.name)) for f in dataclasses.fields(params)
            if not f.metadata.get("static")}


def method_source(method: Method, repetitions: int, seed: int, horizon: float) -> dict:
    """The run config tables of one method (what a config file would hold): the crowd
    scenarios (``repetitions`` of them from ``seed``), the planner, the sliding DS in exact
    mode with the paper's gains and the method's F_n, and the planner's parameters."""
    gains = {**qolo.PAPER_GAINS, "force_limit": method.force_limit}
    return {
        "scenarios": {**CROWD_SCENARIOS, "count": repetitions, "seed": seed},
        "simulation": {"horizon": horizon, "substeps": 4, "latency_steps": 3,
                       "estimator": "ideal", "backend": "planar", "planner": method.planner},
        "controller": {"kind": "sliding_ds", "mode": "exact", "temperature": 1.0,
                       "gains": gains},
        "planner": planner_table(method.planner_params),
    }


def check_request(repetitions: int, horizon: float, example: int | None,
                  gif_fps: int) -> None:
    """Raise ValueError naming the flag for a request outside its range, before any work."""
    if repetitions < 1:
        raise ValueError(f"--repetitions {repetitions}: expected an integer ≥ 1")
    if not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon > 0):
        raise ValueError(f"--horizon {horizon}: expected a positive number of seconds")
    if example is not None and not 0 <= example < repetitions:
        raise ValueError(f"--example {example}: expected a scenario index in "
                         f"[0, {repetitions - 1}] (--repetitions {repetitions})")
    rate = round(1.0 / qolo.CONTROL_PERIOD)
    if not 1 <= gif_fps <= rate:
        raise ValueError(f"--gif-fps {gif_fps}: expected an integer in [1, {rate}] (the "
                         f"control rate is {rate} Hz)")


def method_runs(repetitions: int, seed: int, horizon: float, plant=None,
                latency_steps: int | None = None) -> dict[str, tuple[dict, RunConfig]]:
    """(source tables, validated RunConfig) of every method; a bad value (e.g. a horizon out
    of its range) raises ConfigError naming the field here, before anything is simulated.
    plant: a PlantParams (``--plant`` files) spelled out as the tables' [plant]; None: the
    default plant. latency_steps: the plant files' loop latency (None: the experiment's)."""
    from jaxslide.model.plant_file import plant_to_dict

    runs = {}
    for key, method in METHODS.items():
        source = method_source(method, repetitions, seed, horizon)
        if plant is not None:
            source["plant"] = plant_to_dict(plant)
        if latency_steps is not None:
            source["simulation"]["latency_steps"] = latency_steps
        try:
            runs[key] = (source, run_config_from_dict(source))
        except ConfigError as e:
            raise ConfigError(f"experiment paper-crowd ({key}): {e}") from None
    return runs


def run_paper_crowd(repetitions: int = DEFAULT_REPETITIONS, seed: int = 0,
                    horizon: float = DEFAULT_HORIZON, runs=None):
    """Simulate both methods on the same scenarios, trajectories recorded.

    Returns (scenarios, runs, results): the Scenarios (N = repetitions), the
    :func:`method_runs` of each method, and its :class:`SimResult` (NumPy, trajectories of
    shape (N, T, ...)).
    """
    runs = runs or method_runs(repetitions, seed, horizon)
    scenarios, results = None, {}
    for key, (_, run) in runs.items():
        drawn = generate_scenarios(run.scenarios)
        if scenarios is None:
            scenarios = drawn
        # The methods differ only in their planner and gains: the same scenarios, bit for bit.
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(drawn),
                                                        jax.tree_util.tree_leaves(scenarios)))
        sim = dataclasses.replace(run.sim, record=True)
        results[key] = jax.device_get(simulate(run.params, drawn, sim))
    return scenarios, runs, results


# --- statistics -------------------------------------------------------------------------

def _stat(values) -> dict:
    """{"mean", "std", "n"} of a 1-D sample (None where empty)."""
    x = np.asarray(values, float)
    if x.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "n": int(x.size)}


def pooled_force(means, stds) -> dict:
    """Mean ± std of the force over the pooled samples of several runs of equal weight
    (law of total variance: the mean within-run variance plus the variance of the run
    means), as the paper's std over its tests; and the std of the run means alone.
    means, stds: (R,) per-run mean and std [N]."""
    means, stds = np.asarray(means, float), np.asarray(stds, float)
    out = _stat(means)
    if means.size:
        out["std"] = float(np.sqrt(np.mean(stds**2) + means.var()))
        out["between_runs_std"] = float(means.std())
    return out


def tracked_path(run: RunConfig, trajectory) -> np.ndarray:
    """(N, T, 2) the planner's tracked point (its look-ahead point) at every control step."""
    point = get_planner(run.sim.planner).tracked_point
    poses = np.asarray(trajectory.pose)
    flat = jax.vmap(point, in_axes=(None, 0))(run.params.planner, poses.reshape(-1, 3))
    return np.asarray(flat).reshape(poses.shape[:-1] + (2,))


def line_distance(path, start, attractor) -> np.ndarray:
    """(N, T) distance of ``path`` (N, T, 2) from the straight line through ``start`` (N, 2)
    and ``attractor`` (N, 2) [m] (the metric ``lateral_deviation``'s line)."""
    direction = attractor - start
    direction = direction / np.linalg.norm(direction, axis=-1, keepdims=True)
    rel = path - start[:, None]
    return np.abs(rel[..., 0] * direction[:, None, 1] - rel[..., 1] * direction[:, None, 0])


def trajectory_measures(run: RunConfig, result: SimResult, scenarios: Scenarios) -> dict:
    """Per-scenario measures from the recorded trajectories, (N,) each:

    post_contact_deviation: the largest distance of the tracked point from the straight
        start–attractor line at or after the contact onset [m] (NaN without contact): how
        far the mode drifts away once it has met the adversary;
    turn_rate_rms: √(mean ω²) before reaching the goal (the whole run if never) [rad/s], a
        smoothness measure (the paper: "a smoother trajectory was achieved in DS").
    """
    tr, m = result.trajectory, result.metrics
    path = tracked_path(run, tr)
    distance = line_distance(path, path[:, 0], np.asarray(scenarios.attractor, float))
    time = np.asarray(tr.time, float)
    onset = np.asarray(m.onset_time, float)[:, None]
    contacted = np.asarray(m.contacted) > 0.5
    after = np.where(time >= onset - 1e-9, distance, -np.inf).max(1)
    post = np.where(contacted, after, np.nan)
    before_goal = time <= np.asarray(m.time_to_goal, float)[:, None] + 1e-9
    w = np.asarray(tr.velocity, float)[..., 1]
    rms = np.sqrt((w**2 * before_goal).sum(1) / np.maximum(before_goal.sum(1), 1))
    return {"post_contact_deviation": post, "turn_rate_rms": rms}


def method_summary(metrics, measures: dict, force_limit: float) -> dict:
    """The experiment's statistics of one method over its N scenarios (see the README).

    Sliding force, force error, transient and sliding time are over the runs whose force
    settled into F_n ± band (they have a sliding phase); the peak force and the
    post-contact deviation over the runs with contact; the rest over all runs.
    """
    m = {k: np.asarray(getattr(metrics, k), float) for k in METRIC_NAMES}
    contacted = m["contacted"] > 0.5
    settled = contacted & (m["settled"] > 0.5)
    reached = m["reached_goal"] > 0.5
    sliding = pooled_force(m["mean_force"][settled], m["std_force"][settled])
    error = dict(sliding)
    if sliding["mean"] is not None:
        error["mean"] = sliding["mean"] - force_limit
    bystander = m["bystander_impulse"] > 0.0
    return {
        "force_limit": force_limit,
        "scenarios": int(contacted.size),
        "contacted": int(contacted.sum()),
        "settled": int(settled.sum()),
        "sliding_force": sliding,
        "force_error": error,
        "max_run_sliding_force": (float(m["mean_force"][settled].max()) if settled.any()
                                  else None),
        "peak_force": {**_stat(m["peak_force"][contacted]),
                       "max": float(m["peak_force"].max())},
        "transient_time": _stat(m["transient_time"][settled]),
        "sliding_time": _stat(m["sliding_time"][settled]),
        "reached_goal": int(reached.sum()),
        "time_to_goal": _stat(m["time_to_goal"][reached]),
        "frozen_time": _stat(m["frozen_time"]),
        "lateral_deviation": _stat(m["lateral_deviation"]),
        "post_contact_deviation": _stat(measures["post_contact_deviation"][contacted]),
        "turn_rate_rms": _stat(measures["turn_rate_rms"]),
        "bystander_contact_scenarios": int(bystander.sum()),
        "max_bystander_impulse": float(m["bystander_impulse"].max()),
        "secondary_collisions": int(m["secondary_collisions"].sum()),
        "hull_contact_scenarios": int((m["hull_contact_time"] > 0.0).sum()),
        "peak_hull_force": float(m["peak_hull_force"].max()),
    }


def findings(summary: dict) -> list[dict]:
    """The paper's qualitative findings of Experiment B, each checked on the measured
    ``summary`` (method key → :func:`method_summary`): {"finding", "paper", "measured",
    "holds"}; "holds" is None where a statistic is missing (no sliding phase)."""
    mds, vo = summary["mds"], summary["vo"]

    def mean(s, key):
        return s[key]["mean"]

    def compare(a, b):
        return None if a is None or b is None else bool(a < b)

    def fmt(x, unit):
        return "–" if x is None else f"{x:.2f} {unit}"

    out = []

    def add(finding, paper, measured, holds):
        out.append({"finding": finding, "paper": paper, "measured": measured, "holds": holds})

    add("VO slides at a lower contact force than MDS",
        "VO 25.88 N (F_n 30) < MDS 49.18 N (F_n 45), figures; Table II 46.08 < 54.57 N",
        f"VO {fmt(mean(vo, 'sliding_force'), 'N')}, MDS {fmt(mean(mds, 'sliding_force'), 'N')}",
        compare(mean(vo, "sliding_force"), mean(mds, "sliding_force")))
    e_vo, e_mds = mean(vo, "force_error"), mean(mds, "force_error")
    add("VO tracks its F_n more closely than MDS (smaller |force error|)",
        "VO 1.0 ± 6.9 N, MDS 9.5 ± 5.6 N",
        f"VO {fmt(e_vo, 'N')}, MDS {fmt(e_mds, 'N')}",
        None if e_vo is None or e_mds is None else bool(abs(e_vo) < abs(e_mds)))
    add("MDS's sliding force lies above its F_n", "MDS +9.5 N (text), +4.18 N (figure)",
        f"MDS {fmt(e_mds, 'N')}", None if e_mds is None else bool(e_mds > 0.0))
    add(f"the sliding force stays within the safe {SAFE_SLIDING_FORCE:g} N",
        "within the desired limits of safe contact force",
        f"largest run mean: MDS {fmt(mds['max_run_sliding_force'], 'N')}, VO "
        f"{fmt(vo['max_run_sliding_force'], 'N')}",
        None if mds["max_run_sliding_force"] is None or vo["max_run_sliding_force"] is None
        else bool(max(mds["max_run_sliding_force"], vo["max_run_sliding_force"])
                  < SAFE_SLIDING_FORCE))
    add("no contact with bystanders in either mode", "none",
        f"scenarios with bystander_impulse > 0: MDS {mds['bystander_contact_scenarios']}, "
        f"VO {vo['bystander_contact_scenarios']}",
        mds["bystander_contact_scenarios"] == 0 and vo["bystander_contact_scenarios"] == 0)
    add("VO deviates further from the straight line than MDS after the contact",
        PAPER["path_deviation"],
        f"post-contact deviation VO {fmt(mean(vo, 'post_contact_deviation'), 'm')}, MDS "
        f"{fmt(mean(mds, 'post_contact_deviation'), 'm')}; whole run VO "
        f"{fmt(mean(vo, 'lateral_deviation'), 'm')}, MDS "
        f"{fmt(mean(mds, 'lateral_deviation'), 'm')}",
        compare(mean(mds, "post_contact_deviation"), mean(vo, "post_contact_deviation")))
    add("both modes get past the adversary to the goal", "the robot overcame the pedestrian "
        "in both methods", f"reached: MDS {mds['reached_goal']}/{mds['scenarios']}, VO "
        f"{vo['reached_goal']}/{vo['scenarios']}",
        mds["reached_goal"] == mds["scenarios"] and vo["reached_goal"] == vo["scenarios"])
    add("MDS moves more smoothly than VO (lower RMS turn rate)",
        "a smoother trajectory was achieved in DS controlled motions",
        f"VO {fmt(mean(vo, 'turn_rate_rms'), 'rad/s')}, MDS "
        f"{fmt(mean(mds, 'turn_rate_rms'), 'rad/s')}",
        compare(mean(mds, "turn_rate_rms"), mean(vo, "turn_rate_rms")))
    return out


def choose_example(results: dict) -> int:
    """The scenario shown in the plots and the animation: the first one in which every
    method made contact, settled and reached the goal (a run like the paper's figures),
    else the first in which every method made contact and settled, else the first with
    contact in every method, else 0."""
    for keys in (("contacted", "settled", "reached_goal"), ("contacted", "settled"),
                 ("contacted",)):
        ok = np.logical_and.reduce([np.asarray(getattr(r.metrics, k)) > 0.5
                                    for r in results.values() for k in keys])
        if ok.any():
            return int(np.flatnonzero(ok)[0])
    return 0


def build_report(scenarios: Scenarios, runs: dict, results: dict, settings: dict) -> dict:
    """results.json's content: the settings, the paper's numbers and which are compared,
    per method its config (the run tables), summary and per-scenario metrics, and the
    findings."""
    methods, summary = {}, {}
    for key, (source, run) in runs.items():
        method = METHODS[key]
        measures = trajectory_measures(run, results[key], scenarios)
        summary[key] = method_summary(results[key].metrics, measures, method.force_limit)
        per_scenario = {k: np.asarray(getattr(results[key].metrics, k), float).tolist()
                        for k in METRIC_NAMES}
        per_scenario.update({k: [None if math.isnan(x) else float(x) for x in v]
                             for k, v in measures.items()})
        methods[key] = {"label": method.label, "planner": method.planner,
                        "force_limit": method.force_limit, "config": source,
                        "summary": summary[key], "per_scenario": per_scenario}
    paper = {**PAPER, "mds": {**PAPER["mds"], "force_error_from_figure":
                              round(figure_force_error("mds"), 2)},
             "vo": {**PAPER["vo"], "force_error_from_figure": round(figure_force_error("vo"), 2)}}
    return {"experiment": "paper-crowd", "settings": settings, "paper": paper,
            "compared_with": COMPARISON, "methods": methods, "findings": findings(summary)}


def _pm(stat: dict, digits: int = 2) -> str:
    if stat["mean"] is None:
        return "–"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def format_table(report: dict) -> str:
    """The printed comparison: one row per quantity, each method's measurement beside the
    paper's number, then the findings."""
    s = {k: report["methods"][k]["summary"] for k in METHODS}
    p = report["paper"]

    def paper_pm(values):
        return f"{values[0]:.2f} ± {values[1]:.2f}"

    def count(key):
        return lambda x: f"{x[key]}/{x['scenarios']}"
    rows = [
        ("F_n [N]", lambda x: f"{x['force_limit']:.0f}", lambda k: f"{p[k]['force_limit']:.0f}"),
        ("contact with the adversary", count("contacted"), lambda k: "all"),
        ("settled into F_n ± 20 N", count("settled"), lambda k: ""),
        ("sliding force [N] (figure)", lambda x: _pm(x["sliding_force"]),
         lambda k: paper_pm(p[k]["sliding_force_figure"])),
        ("  Table II [N]", lambda x: "", lambda k: paper_pm(p[k]["sliding_force_table_ii"])),
        ("force error [N] (text)", lambda x: _pm(x["force_error"]),
         lambda k: paper_pm(p[k]["force_error"])),
        ("  from the figure [N]", lambda x: "", lambda k: f"{figure_force_error(k):+.2f}"),
        ("peak force [N]", lambda x: _pm(x["peak_force"], 1), lambda k: ""),
        ("transient time [s]", lambda x: _pm(x["transient_time"]), lambda k: ""),
        ("sliding time [s]", lambda x: _pm(x["sliding_time"]), lambda k: ""),
        ("reached the goal", count("reached_goal"), lambda k: "yes"),
        ("time to goal [s]", lambda x: _pm(x["time_to_goal"]), lambda k: ""),
        ("lateral deviation [m]", lambda x: _pm(x["lateral_deviation"]),
         lambda k: "VO > MDS" if k == "vo" else ""),
        ("  after contact [m]", lambda x: _pm(x["post_contact_deviation"]), lambda k: ""),
        ("RMS turn rate [rad/s]", lambda x: _pm(x["turn_rate_rms"]),
         lambda k: "MDS smoother" if k == "mds" else ""),
        ("bystander contacts", lambda x: f"{x['bystander_contact_scenarios']} scenarios",
         lambda k: "none"),
        ("hull contacts", lambda x: f"{x['hull_contact_scenarios']} scenarios", lambda k: ""),
    ]
    head = (f"{'':<27} | {'MDS (modulated_ds)':>18} {'paper':>14} | "
            f"{'VO (vo_assist)':>18} {'paper':>14}")
    lines = [head, "-" * len(head)]
    for name, measured, paper in rows:
        lines.append(f"{name:<27} | {measured(s['mds']):>18} {paper('mds'):>14} | "
                     f"{measured(s['vo']):>18} {paper('vo'):>14}")
    lines.append("")
    lines.append("paper's findings:")
    for f in report["findings"]:
        verdict = {True: "holds", False: "differs", None: "n/a"}[f["holds"]]
        lines.append(f"  [{verdict:>7}] {f['finding']}: {f['measured']} (paper: {f['paper']})")
    return "\n".join(lines)


def write_results(report: dict, out_dir: Path) -> Path:
    """``out_dir/results.json`` (:func:`build_report`)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "results.json"
    path.write_text(json.dumps(report, indent=1) + "\n")
    return path


def write_run_folders(runs: dict, results: dict, out_dir: Path) -> dict[str, Path]:
    """``out_dir/runs/<method>/``: ``config.json`` (the run tables, as ``jaxslide simulate``
    writes them) and ``metrics.json`` (per-scenario metrics), so that ``jaxslide render
    DIR/runs/<method> --scenario K`` animates any scenario of either method."""
    folders = {}
    for key, (source, _) in runs.items():
        folder = out_dir / "runs" / key
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "config.json").write_text(json.dumps(
            {"source": source, "config_file": None,
             "written_by": "jaxslide experiment paper-crowd"}, indent=2) + "\n")
        per_scenario = {k: np.asarray(getattr(results[key].metrics, k), float).tolist()
                        for k in METRIC_NAMES}
        (folder / "metrics.json").write_text(json.dumps({"per_scenario": per_scenario},
                                                        indent=1))
        folders[key] = folder
    return folders


# --- plots ---------------------------------------------------------------------------------

#: Colour of each crowd role on the path plot.
ROLE_COLOURS = {"target": "tab:red", "screen": "0.45", "crosser": "tab:blue",
                "counterflow": "tab:green", "bystander": "tab:purple"}


def _instants(time: np.ndarray, onset: float, contacted: bool) -> np.ndarray:
    """Control-step indices of the instants marked on a path: t = 0 and PATH_INSTANTS about
    the onset (with contact), else four evenly spaced times."""
    if contacted:
        times = [0.0] + [onset + dt for dt in PATH_INSTANTS]
    else:
        times = list(np.linspace(0.0, time[-1], 4))
    idx = np.searchsorted(time, np.clip(times, time[0], time[-1]))
    return np.unique(np.minimum(idx, time.size - 1))


def modulated_field(params: ModulatedDS, scenario_index: int, scenarios: Scenarios,
                    trajectory, step: int, xs: np.ndarray, ys: np.ndarray):
    """The MDS planner's field at control step ``step`` of a recorded scenario: (velocity
    (Y, X, 2) [m/s], inside (Y, X) bool) on the grid ``xs`` (X,) × ``ys`` (Y,) [m], with the
    pedestrians where they were then (their velocities by central differences of the
    record; the invisible adversary weighed out as in the rollout). ``inside``: within a
    visible pedestrian's obstacle boundary (r_p + clearance + margin)."""
    i = scenario_index
    positions = np.asarray(trajectory.ped_position[i], float)
    time = np.asarray(trajectory.time[i], float)
    velocities = np.gradient(positions, time, axis=0)
    view = PlannerView(attractor=np.asarray(scenarios.attractor[i], np.float32),
                       max_speed=np.asarray(scenarios.nominal_speed[i], np.float32),
                       ped_position=positions[step].astype(np.float32),
                       ped_velocity=velocities[step].astype(np.float32),
                       ped_radius=np.asarray(scenarios.ped_radius[i], np.float32),
                       ped_visible=np.asarray(scenarios.ped_visible[i], np.float32))
    obstacles = pedestrian_obstacles(params, view)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx, gy], -1).reshape(-1, 2).astype(np.float32)
    field = jax.vmap(lambda x: modulated_velocity(params, x, view.attractor, view.max_speed,
                                                  obstacles))(grid)
    radius = np.asarray(obstacles.semi_axes)[:, 0]
    gap = np.linalg.norm(grid[:, None] - positions[step][None], axis=-1) - radius[None]
    inside = ((gap < 0.0) & (view.ped_visible[None] > 0.5)).any(1)
    return np.asarray(field).reshape(gy.shape + (2,)), inside.reshape(gy.shape)


def plot_paths(scenarios: Scenarios, runs: dict, results: dict, example: int,
               out_dir: Path) -> Path:
    """``paths.png``: per method, the example scenario from above: the planner's tracked
    point and every pedestrian's path, their positions (circles; the robot's bumper circle)
    at t = 0 and about the contact onset, and for MDS its modulated field (streamlines) at
    the onset, as the planner saw the crowd then (the invisible adversary not in it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    i = example
    roles = crowd_roles(int(scenarios.ped_radius.shape[1]))
    radius = np.asarray(scenarios.ped_radius[i], float)
    attractor = np.asarray(scenarios.attractor[i], float)
    keys = list(runs)
    everything = [np.asarray(results[k].trajectory.ped_position[i]).reshape(-1, 2)
                  for k in keys] + [np.asarray(results[k].trajectory.pose[i, :, :2])
                                    for k in keys] + [attractor[None]]
    lo = np.min(np.concatenate(everything), 0) - 0.6
    hi = np.max(np.concatenate(everything), 0) + 0.6
    lo[0], hi[0] = max(lo[0], -1.0), min(hi[0], attractor[0] + 1.0)
    lo[1], hi[1] = max(lo[1], -3.0), min(hi[1], 3.0)
    width, legend_height = 11.0, 0.6  # [in]
    panel = (width - 1.0) * (hi[1] - lo[1]) / (hi[0] - lo[0]) + 0.5  # equal aspect, title
    height = len(keys) * panel + 0.5 + legend_height
    fig, axes = plt.subplots(len(keys), 1, squeeze=False, sharex=True,
                             figsize=(width, height))
    for row, key in enumerate(keys):
        ax = axes[row, 0]
        run = runs[key][1]
        tr, m = results[key].trajectory, results[key].metrics
        time = np.asarray(tr.time[i], float)
        contacted = bool(np.asarray(m.contacted[i]) > 0.5)
        onset = float(m.onset_time[i])
        marks = _instants(time, onset, contacted)
        if key == "mds":
            step = int(np.searchsorted(time, onset)) if contacted else int(marks[len(marks) // 2])
            step = min(step, time.size - 1)
            xs = np.linspace(lo[0], hi[0], FIELD_GRID[0])
            ys = np.linspace(lo[1], hi[1], FIELD_GRID[1])
            field, inside = modulated_field(run.params.planner, i, scenarios, tr, step, xs, ys)
            u = np.where(inside, np.nan, field[..., 0])
            v = np.where(inside, np.nan, field[..., 1])
            speed = np.hypot(u, v)
            ax.streamplot(xs, ys, u, v, color=speed, cmap="Greys", density=1.3, linewidth=0.6,
                          arrowsize=0.7, zorder=0)
            ax.set_title(f"MDS (modulated_ds, F_n = {METHODS[key].force_limit:g} N): "
                         f"streamlines of the modulated field at t = {time[step]:.2f} s",
                         fontsize=9)
            for j in np.flatnonzero(np.asarray(scenarios.ped_visible[i]) > 0.5):
                boundary = radius[j] + float(run.params.planner.clearance
                                             + run.params.planner.safety_margin)
                ax.add_patch(Circle(np.asarray(tr.ped_position[i, step, j]), boundary,
                                    fill=False, ls=":", lw=0.7, color="0.3", zorder=1))
        else:
            ax.set_title(f"VO driver assist (vo_assist, F_n = {METHODS[key].force_limit:g} N), "
                         "operator: straight to the attractor at 0.65 m/s", fontsize=9)
        path = tracked_path(run, tr)[i]
        ax.plot(path[:, 0], path[:, 1], "k-", lw=1.4, zorder=5)
        positions = np.asarray(tr.ped_position[i], float)
        for j, role in enumerate(roles):
            ax.plot(positions[:, j, 0], positions[:, j, 1], color=ROLE_COLOURS[role], lw=0.8,
                    alpha=0.7, zorder=2)
        geometry = run.params.plant.geometry
        for n, k in enumerate(marks):
            alpha = 0.25 + 0.75 * (n + 1) / len(marks)
            for j, role in enumerate(roles):
                ax.add_patch(Circle(positions[k, j], radius[j], color=ROLE_COLOURS[role],
                                    alpha=alpha, zorder=3))
            x, y, theta = np.asarray(tr.pose[i, k], float)
            centre = np.array([x, y]) + float(geometry.offset) * np.array([math.cos(theta),
                                                                           math.sin(theta)])
            ax.add_patch(Circle(centre, float(geometry.radius), fill=False, color="k",
                                alpha=alpha, lw=1.0, zorder=4))
            ax.annotate(f"{time[k]:.1f} s", centre + np.array([0.0, float(geometry.radius)]),
                        fontsize=7, ha="center", va="bottom", zorder=6)
        ax.plot(*attractor, "*", color="tab:green", ms=12, zorder=6)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_ylabel("y [m]")
        when = f"contact at t = {onset:.2f} s" if contacted else "no contact"
        ax.text(0.01, 0.02, f"scenario {i}: {when}, "
                f"lateral deviation {float(m.lateral_deviation[i]):.2f} m; positions at the "
                "times marked (darker: later)",
                transform=ax.transAxes, fontsize=8,
                bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})
    axes[-1, 0].set_xlabel("x [m]")
    handles = [Line2D([], [], color="k", lw=1.4, label="tracked point (look-ahead)"),
               Line2D([], [], color="k", marker="o", ls="", mfc="none", label="bumper circle"),
               Line2D([], [], color="tab:green", marker="*", ls="", ms=10, label="attractor")]
    labels = {"target": "adversary (invisible to the planner)", "screen": "screen"}
    handles += [Line2D([], [], color=c, marker="o", ls="-", lw=0.8, label=labels.get(r, r))
                for r, c in ROLE_COLOURS.items() if r in roles]
    fig.legend(handles=handles, loc="upper center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1.0 - legend_height / height))
    path_file = out_dir / "paths.png"
    fig.savefig(path_file, dpi=110)
    plt.close(fig)
    return path_file


def plot_forces(runs: dict, results: dict, example: int, out_dir: Path) -> Path:
    """``force_vs_time.png``: per method, the bumper force against time from contact onset of
    every run with contact (the example bold, the others thin), F_n and F_n ± band, and the
    example's transient phase shaded (onset to onset + transient_time, from the metrics;
    censored at the horizon where it never settled)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxslide.model.planar import ARC_HALF_WIDTH

    keys = list(runs)
    fig, axes = plt.subplots(1, len(keys), figsize=(6.0 * len(keys), 3.6), sharey=True,
                             squeeze=False)
    for col, key in enumerate(keys):
        ax = axes[0, col]
        tr, m = results[key].trajectory, results[key].metrics
        band = runs[key][1].sim.metrics.band
        fn = METHODS[key].force_limit
        contacted = np.asarray(m.contacted) > 0.5
        for i in np.flatnonzero(contacted):
            force = np.asarray(tr.ped_force[i], float)
            on_arc = np.abs(np.asarray(tr.contact_angle[i])) < float(ARC_HALF_WIDTH)
            t = np.asarray(tr.time[i], float) - float(m.onset_time[i])
            bold = i == example
            ax.plot(t, np.where(on_arc, force, 0.0).sum(-1), lw=1.4 if bold else 0.6,
                    color="tab:blue" if bold else "0.6", alpha=1.0 if bold else 0.7,
                    zorder=3 if bold else 2,
                    label=f"scenario {i} (example)" if bold else None)
        if contacted[example]:
            transient = float(m.transient_time[example])
            settled = bool(np.asarray(m.settled[example]) > 0.5)
            ax.axvspan(0.0, transient, color="tab:orange", alpha=0.2, zorder=1,
                       label=f"transient {transient:.2f} s"
                             + ("" if settled else " (never settled)"))
        ax.axhline(fn, color="k", ls="--", lw=0.8, label=f"F_n = {fn:g} N")
        ax.axhspan(fn - band, fn + band, color="k", alpha=0.05, zorder=0,
                   label=f"F_n ± {band:g} N")
        ax.set_xlim(-0.5, 6.0)
        ax.set_xlabel("time from contact onset [s]")
        ax.set_title(f"{METHODS[key].label} ({METHODS[key].planner}): "
                     f"{int(contacted.sum())} runs with contact", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
    axes[0, 0].set_ylabel("contact force on the bumper arc [N]")
    fig.tight_layout()
    path = out_dir / "force_vs_time.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_animation(method: str, run: RunConfig, result: SimResult, scenarios: Scenarios,
                    example: int, out: Path, fps: int) -> Path:
    """Animate scenario ``example`` of ``method``'s recorded run as the top view of
    ``jaxslide render`` (:func:`jaxslide.render.frame_data`, :func:`~jaxslide.render.scene_of`,
    :func:`~jaxslide.render.draw_frame`) at ``fps`` frames per second into ``out`` (.gif, or
    .mp4 with ffmpeg). The view is cropped to the robot's corridor (ANIMATION_HALF_WIDTH to
    either side of its path, from behind the start to past the attractor): the crossers walk
    10 m and more off the path, which would shrink the robot to a few pixels. ``jaxslide
    render DIR/runs/<method> --scenario K`` re-simulates any scenario with the whole view."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation

    from jaxslide import render

    writer_name = render.check_out(out)
    trajectory = jax.tree_util.tree_map(lambda x: np.asarray(x[example]), result.trajectory)
    geometry = run.params.plant.geometry
    radius, offset = float(geometry.radius), float(geometry.offset)
    frames = render.frame_data(trajectory, float(run.params.controller.time_step), fps,
                               radius, offset)
    attractor = np.asarray(scenarios.attractor[example], float)
    path = frames.path
    lo = np.minimum(path.min(0), attractor) - np.array([1.0, ANIMATION_HALF_WIDTH])
    hi = np.maximum(path.max(0), attractor) + np.array([1.0, ANIMATION_HALF_WIDTH])
    # The view from the pedestrians clipped into the corridor (only for its limits).
    cropped = frames._replace(ped_position=np.clip(frames.ped_position, lo, hi))
    m = METHODS[method]
    xi_max = float(run.params.controller.sliding.max_contact_speed)
    title = (f"Experiment B, {m.label} ({m.planner}), scenario {example}: adversarial "
             f"pedestrian (blue) invisible to the planner\nsliding_ds (exact), F_n = "
             f"{m.force_limit:g} N, ξ_max = {xi_max:g} m/s, "
             f"{float(scenarios.nominal_speed[example]):.2f} m/s")
    scene = render.scene_of(cropped, radius, offset, np.asarray(scenarios.ped_radius[example]),
                            attractor, m.force_limit, title)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=render.figure_size(scene))
    left, bottom, top = 0.8, 0.55, 0.6  # room for the labels and the title [in], as render's
    width, height = fig.get_size_inches()
    fig.subplots_adjust(left=left / width, right=(left + render.VIEW_WIDTH) / width,
                        bottom=bottom / height, top=1.0 - top / height)
    writer = animation.writers[writer_name](fps=fps)
    try:
        with writer.saving(fig, str(out), render.DPI):
            for i in range(len(frames.period)):
                render.draw_frame(ax, frames, i, scene)
                writer.grab_frame()
    finally:
        plt.close(fig)
    return out
