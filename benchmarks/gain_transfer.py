"""Gains across plants (sim-to-real, issue 15 part 3): do tuned gains survive the gap?

Every gain set is scored with the tuner's objective (configs/tune.toml: its terms and weights)
and the key SPEC §7 metrics on one held-out scenario set (the config's distribution, its own
seed ``--seed``, exact mode: the switches the robot runs), on each plant:

- ``hand-set``: the built-in plant (latency 3, the config's);
- ``settle``, ``return``: the documented plant fit's plant files
  (``benchmarks/results/calibrate_plant_cpu/plant_*.json``, latency 1 and 6 as fitted);
- ``settle+noise``: the settle plant with the sensor noise at the level the real controller
  sees (``--noise-force`` / ``--noise-moment``, README: the paper's Table I RNN test error);
- ``settle+lat6``: the settle plant with 6 control periods (30 ms) of latency;
- ``draws``: ``--draws`` held-out plants around the settle fit: each identified parameter
  drawn uniformly within ±``--spread`` of its fitted unit coordinate (the plausible range
  mapped to [0, 1], log-scaled where the fit is), clipped to the range; the fit's Jacobian is
  rank-deficient, so its Laplace std is no spread to draw from (README);
- ``draws+noise+lat6``: the same draws with both the noise and the 6-period latency.

Gain sets: the paper's (SPEC §4), the tuned ones of the GPU run on the hand-set plant
(``--hand-gains``), the ones tuned on the settle plant (``--settle-gains``: a gains.json of
``jaxslide tune --config configs/tune.toml --plant .../plant_settle.json``), and the freeze and
no-reaction controllers as references.

    python benchmarks/gain_transfer.py --json benchmarks/results/gain_transfer_cpu.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxslide.config import load_tune_config  # noqa: E402
from jaxslide.control.sliding_ds import SlidingDSGains  # noqa: E402
from jaxslide.identify.plant import PARAMETERS, apply_values, unit_to_value, value_to_unit  # noqa: E402
from jaxslide.model.params import PlantParams  # noqa: E402
from jaxslide.model.plant_file import read_plants  # noqa: E402
from jaxslide.simulate import simulate, start_distance  # noqa: E402
from jaxslide.tune.objective import (aggregate, eval_sim, evaluation_params,  # noqa: E402
                                     objective_terms, scenario_costs)
from jaxslide.tune.streams import scenario_stream  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
CALIBRATION = RESULTS / "calibrate_plant_cpu.json"
PLANT_FILES = {"settle": RESULTS / "calibrate_plant_cpu" / "plant_settle.json",
               "return": RESULTS / "calibrate_plant_cpu" / "plant_return.json"}
HAND_GAINS = RESULTS / "tune_gpu_h100" / "gains.json"
SETTLE_GAINS = RESULTS / "gain_transfer_cpu" / "tune_settle" / "gains.json"
ROBUST_GAINS = RESULTS / "tune_robust_cpu" / "gains.json"
#: The held-out plants' and scenarios' own stream (not the tuner's held-out stream 2^31 - 1).
SCENARIO_STREAM = 2**31 - 17
#: The noise the real controller sees: the paper's Table I RNN test std of the estimate
#: (F_x 9.99 N, F_y 14.99 N -> their RMS; M_z 0.82 N·m), as white noise on the ideal wrench.
TABLE_I_FORCE = math.sqrt((9.99**2 + 14.99**2) / 2)
TABLE_I_MOMENT = 0.82
LATENCY_REAL = 6
#: The key SPEC §7 metrics of the table (means over the held-out scenarios).
KEY_METRICS = ("peak_force", "mean_force", "std_force", "transient_time", "settled",
               "time_above_quasi_static", "progress", "reached_goal", "frozen_time",
               "hull_contact_time")
SLIDING_NAMES = tuple(f.name for f in dataclasses.fields(SlidingDSGains))


def read_gains(path) -> dict:
    """A gains.json (sliding-DS gains by name), unknown keys refused."""
    table = json.loads(Path(path).read_text())
    bad = sorted(set(table) - set(SLIDING_NAMES))
    if bad:
        raise ValueError(f"{path}: {bad} are not sliding-DS gains")
    return {k: float(v) for k, v in table.items()}


def gain_sets(hand_gains, settle_gains, references: bool = True,
              robust_gains=None) -> dict[str, dict]:
    """{name: {"kind": controller kind, "gains": {name: value}}}; a missing settle or robust
    file is left out (with a line)."""
    paper = dataclasses.asdict(SlidingDSGains())
    sets = {"paper": {"kind": "sliding_ds", "gains": paper},
            "tuned hand-set": {"kind": "sliding_ds", "gains": {**paper, **read_gains(hand_gains)}}}
    if settle_gains and Path(settle_gains).is_file():
        sets["tuned settle"] = {"kind": "sliding_ds",
                                "gains": {**paper, **read_gains(settle_gains)}}
    elif settle_gains:
        print(f"no {settle_gains}: the settle-tuned gains are left out")
    if robust_gains and Path(robust_gains).is_file():
        sets["tuned robust"] = {"kind": "sliding_ds",
                                "gains": {**paper, **read_gains(robust_gains)}}
    elif robust_gains:
        print(f"no {robust_gains}: the robust-tuned gains are left out")
    if references:
        sets["freeze"] = {"kind": "freeze", "gains": paper}
        sets["none"] = {"kind": "none", "gains": paper}
    return sets


def fitted_units(calibration=CALIBRATION, definition: str = "settle") -> dict[str, float]:
    """{parameter: unit coordinate} of the fit's chosen plant (its ``best.u``)."""
    fit = json.loads(Path(calibration).read_text())
    best = fit["definitions"][definition]["best"]
    names = fit["config"]["parameters"]
    return {n: float(u) for n, u in zip(names, best["u"])}


def perturbed_values(center: dict[str, float], spread: float, draws: int,
                     seed: int) -> list[dict[str, float]]:
    """``draws`` plants around ``center`` (unit coordinates): each parameter uniform within
    ±spread of its coordinate, clipped to [0, 1], mapped back to its value."""
    rng = np.random.default_rng(seed)
    names = list(center)
    c = np.array([center[n] for n in names])
    u = np.clip(c + rng.uniform(-spread, spread, (draws, len(names))), 0.0, 1.0)
    return [{n: float(unit_to_value(PARAMETERS[n], row[i])) for i, n in enumerate(names)}
            for row in u]


def with_noise(plant: PlantParams, force, moment) -> PlantParams:
    return plant.replace(sensor=plant.sensor.replace(force_noise=float(force),
                                                     moment_noise=float(moment)))


def plant_variants(config, spread: float, draws: int, seed: int, noise=(TABLE_I_FORCE,
                   TABLE_I_MOMENT), latency_real: int = LATENCY_REAL) -> list[dict]:
    """[{"name", "group", "plant": PlantParams, "latency": int}] (module docstring)."""
    base_plant, base_lat = config.run.params.plant, config.run.sim.latency_steps
    files = {}
    for name, path in PLANT_FILES.items():
        plant, sim = read_plants([path], base_plant, config.run.sim)
        files[name] = (plant, sim.latency_steps)
    settle, settle_lat = files["settle"]
    out = [{"name": "hand-set", "group": "hand-set", "plant": base_plant, "latency": base_lat},
           {"name": "settle", "group": "settle", "plant": settle, "latency": settle_lat},
           {"name": "return", "group": "return", "plant": files["return"][0],
            "latency": files["return"][1]},
           {"name": "settle+noise", "group": "settle+noise",
            "plant": with_noise(settle, *noise), "latency": settle_lat},
           {"name": f"settle+lat{latency_real}", "group": f"settle+lat{latency_real}",
            "plant": settle, "latency": latency_real}]
    center = fitted_units()
    for i, values in enumerate(perturbed_values(center, spread, draws, seed)):
        plant, _ = apply_values(values, settle, None)
        out.append({"name": f"draw {i}", "group": "draws", "plant": plant,
                    "latency": settle_lat, "values": values})
        out.append({"name": f"draw {i}+noise+lat{latency_real}",
                    "group": f"draws+noise+lat{latency_real}",
                    "plant": with_noise(plant, *noise), "latency": latency_real,
                    "values": values})
    return out


def make_evaluator(config):
    """evaluate(params, scenarios, sim) -> (objective, terms (means), key metrics (means)),
    jitted with ``sim`` static (one compile per latency and controller kind)."""
    objective = config.objective

    def run(params, scenarios, sim):
        m = simulate(params, scenarios, sim).metrics
        d = start_distance(params, scenarios, sim)
        costs = scenario_costs(objective, m, d)
        terms = {k: jnp.mean(v) for k, v in objective_terms(m, d).items()}
        metrics = {k: jnp.mean(getattr(m, k).astype(costs.dtype)) for k in KEY_METRICS}
        return aggregate(objective, costs), terms, metrics

    return jax.jit(run, static_argnums=2)


def evaluate(evaluator, config, gain_set: dict, variant: dict, scenarios) -> dict:
    params = evaluation_params(config)
    ctrl = params.controller
    ctrl = ctrl.replace(kind=gain_set["kind"], sliding=ctrl.sliding.replace(**gain_set["gains"]))
    params = params.replace(controller=ctrl, plant=variant["plant"])
    sim = dataclasses.replace(eval_sim(config), latency_steps=variant["latency"])
    value, terms, metrics = jax.device_get(evaluator(params, scenarios, sim))
    return {"objective": float(value), "terms": {k: float(v) for k, v in terms.items()},
            "metrics": {k: float(v) for k, v in metrics.items()}}


def summarise(rows: list[dict]) -> dict:
    """Mean and std (ddof 0) of the objective, each term and metric over ``rows``."""
    def stat(values):
        a = np.asarray(values, float)
        return {"mean": float(a.mean()), "std": float(a.std())}
    return {"n": len(rows), "objective": stat([r["objective"] for r in rows]),
            "terms": {k: stat([r["terms"][k] for r in rows]) for k in rows[0]["terms"]},
            "metrics": {k: stat([r["metrics"][k] for r in rows]) for k in rows[0]["metrics"]}}


def environment() -> dict:
    import jaxlib
    dev = jax.devices()[0]
    return {"device": {"platform": dev.platform, "device_kind": dev.device_kind,
                       "cpu_count": os.cpu_count(), "machine": platform.machine()},
            "versions": {"python": platform.python_version(), "jax": jax.__version__,
                         "jaxlib": jaxlib.__version__, "numpy": np.__version__}}


def format_table(groups: list[str], sets: list[str], summary: dict) -> str:
    """Objective (mean ± std over a group's plants) per gain set (rows) × plant group."""
    head = "| gains | " + " | ".join(groups) + " |"
    lines = [head, "|---|" + "---:|" * len(groups)]
    for s in sets:
        cells = []
        for g in groups:
            o = summary[s][g]["objective"]
            cells.append(f"{o['mean']:.3f}" if summary[s][g]["n"] == 1
                         else f"{o['mean']:.3f} ± {o['std']:.3f}")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_metrics(groups, sets, summary, names=("peak_force", "mean_force", "transient_time",
                                                 "progress", "time_above_quasi_static")) -> str:
    lines = ["| gains | plants | " + " | ".join(names) + " |",
             "|---|---|" + "---:|" * len(names)]
    for s in sets:
        for g in groups:
            m = summary[s][g]["metrics"]
            lines.append(f"| {s} | {g} | " + " | ".join(f"{m[n]['mean']:.3g}" for n in names)
                         + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "tune.toml"))
    ap.add_argument("--count", type=int, default=1024, help="held-out scenarios")
    ap.add_argument("--horizon", type=float, help="override simulation.horizon [s]")
    ap.add_argument("--draws", type=int, default=8, help="perturbed plants")
    ap.add_argument("--spread", type=float, default=0.25,
                    help="± half-width of the draws in unit coordinates")
    ap.add_argument("--seed", type=int, default=15, help="seed of the draws and scenarios")
    ap.add_argument("--hand-gains", default=str(HAND_GAINS))
    ap.add_argument("--settle-gains", default=str(SETTLE_GAINS))
    ap.add_argument("--robust-gains", default=str(ROBUST_GAINS),
                    help="gains tuned over plants ([tune.plants], configs/tune_robust.toml)")
    ap.add_argument("--no-references", action="store_true", help="no freeze/none rows")
    ap.add_argument("--json", help="write the report here")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    config = load_tune_config(args.config)
    if args.horizon is not None:
        config = dataclasses.replace(config, run=dataclasses.replace(
            config.run, sim=dataclasses.replace(config.run.sim, horizon=args.horizon)))
    settings = dataclasses.replace(config.settings, seed=args.seed)
    scenarios = scenario_stream(dataclasses.replace(config, settings=settings),
                                SCENARIO_STREAM, args.count)
    sets = gain_sets(args.hand_gains, args.settle_gains, not args.no_references,
                     args.robust_gains)
    variants = plant_variants(config, args.spread, args.draws, args.seed)
    evaluator = make_evaluator(config)

    results = {s: [] for s in sets}
    for s, gain_set in sets.items():
        ts = time.perf_counter()
        for v in variants:
            results[s].append({"plant": v["name"], "group": v["group"],
                               **evaluate(evaluator, config, gain_set, v, scenarios)})
        print(f"{s}: {len(variants)} plants in {time.perf_counter() - ts:.1f} s", flush=True)
    groups = list(dict.fromkeys(v["group"] for v in variants))
    summary = {s: {g: summarise([r for r in results[s] if r["group"] == g]) for g in groups}
               for s in sets}
    table = format_table(groups, list(sets), summary)
    print("\nobjective (configs/tune.toml's terms; mean ± std over the plant draws):")
    print(table)
    print("\nkey metrics (means over the held-out scenarios; over the draws):")
    print(format_metrics(groups, list(sets), summary))
    wall = time.perf_counter() - t0
    report = {
        "config": {"file": os.path.relpath(args.config, ROOT), "count": args.count,
                   "horizon": config.run.sim.horizon, "substeps": config.run.sim.substeps,
                   "eval_mode": config.settings.eval_mode, "scenario_seed": [args.seed,
                                                                             SCENARIO_STREAM],
                   "draws": args.draws, "spread_unit": args.spread, "draw_seed": args.seed,
                   "noise": {"force_noise": TABLE_I_FORCE, "moment_noise": TABLE_I_MOMENT,
                             "source": "paper Table I RNN test std (F_x 9.99, F_y 14.99 N: "
                                       "RMS; M_z 0.82 N·m), white on the ideal estimate"},
                   "latency_real": LATENCY_REAL, "plant_files": {
                       k: os.path.relpath(p, ROOT) for k, p in PLANT_FILES.items()},
                   "objective": dataclasses.asdict(config.objective)},
        "gain_sets": sets,
        "plants": [{k: v[k] for k in ("name", "group", "latency")}
                   | ({"values": v["values"]} if "values" in v else {}) for v in variants],
        "results": results, "summary": summary, "table": table,
        "wall_seconds": wall, **environment()}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.json}")
    print(f"{wall:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
