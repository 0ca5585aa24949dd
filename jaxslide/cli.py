"""The ``jaxslide`` command line.

    jaxslide experiment paper-speeds --out DIR   Experiment A (SPEC §9) with all controllers
    jaxslide simulate --config FILE --out DIR    a batch of scenarios from a config file
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from jaxslide.control.sliding_ds import CONTROLLERS


def _experiment_paper_speeds(args) -> int:
    from jaxslide.experiments import paper_speeds as exp
    from jaxslide.simulate import SimConfig

    config = SimConfig(horizon=args.horizon, substeps=args.substeps,
                       latency_steps=args.latency_steps, record=not args.no_plots)
    rows, results = exp.run_paper_speeds(repetitions=args.repetitions, seed=args.seed,
                                         controllers=tuple(args.controllers), config=config)
    print("Experiment A: contact control at several speeds (SPEC §9), "
          f"{args.repetitions} repetitions per speed, seed {args.seed}")
    print(exp.format_table(rows))
    out = Path(args.out)
    print(f"\nwrote {exp.write_results(rows, out)}")
    if not args.no_plots:
        shown = tuple(c for c in ("sliding_ds", "freeze") if c in args.controllers)
        for p in exp.plot_results(results, out, args.repetitions, controllers=shown
                                  or tuple(args.controllers[:1])):
            print(f"wrote {p}")
    return 0


def _summarise(metrics, scenarios) -> list[dict]:
    from jaxslide.metrics import METRIC_NAMES
    from jaxslide.model.scenarios import BEHAVIOURS, PEDESTRIAN_TYPES

    rows = []
    behaviour = np.asarray(scenarios.behaviour)
    ptype = np.asarray(scenarios.ped_type)[:, 0]
    for b, bname in enumerate(BEHAVIOURS):
        for t, tname in enumerate(PEDESTRIAN_TYPES):
            sel = (behaviour == b) & (ptype == t)
            if not sel.any():
                continue
            row = {"behaviour": bname, "pedestrian": tname, "count": int(sel.sum())}
            for key in METRIC_NAMES:
                row[key] = float(np.asarray(getattr(metrics, key))[sel].astype(float).mean())
            rows.append(row)
    return rows


def _simulate(args) -> int:
    import jax

    from jaxslide.config import load_run_config
    from jaxslide.metrics import METRIC_NAMES
    from jaxslide.model.scenarios import generate_scenarios
    from jaxslide.simulate import simulate

    run = load_run_config(args.config)
    scenarios = generate_scenarios(run.scenarios)
    result = jax.device_get(simulate(run.params, scenarios, run.sim))
    rows = _summarise(result.metrics, scenarios)
    keys = ("peak_force", "mean_force", "transient_time", "progress", "frozen_time",
            "time_above_quasi_static", "secondary_collisions")
    print(f"{scenarios.size} scenarios, controller {run.params.controller.kind} "
          f"({run.params.controller.mode}), horizon {run.sim.horizon} s")
    print(f"{'behaviour':<12}{'pedestrian':<11}{'n':>5} " + " ".join(f"{k[:14]:>14}" for k in keys))
    for r in rows:
        print(f"{r['behaviour']:<12}{r['pedestrian']:<11}{r['count']:>5} "
              + " ".join(f"{r[k]:>14.3f}" for k in keys))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    per_scenario = {k: np.asarray(getattr(result.metrics, k)).astype(float).tolist()
                    for k in METRIC_NAMES}
    (out / "metrics.json").write_text(json.dumps({"summary": rows, "per_scenario": per_scenario},
                                                 indent=1))
    print(f"wrote {out / 'metrics.json'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxslide",
        description="Differentiable batched simulation of sliding-DS contact control "
                    "(Paez-Granados et al., ICRA 2022).")
    sub = parser.add_subparsers(dest="command", required=True)

    exp = sub.add_parser("experiment", help="run one of the paper's experiments")
    exp_sub = exp.add_subparsers(dest="experiment", required=True)
    ps = exp_sub.add_parser(
        "paper-speeds",
        help="Experiment A: static person hit at 0.5/0.75/1.0/1.25 m/s, gamma ~ pi/6",
        description="Experiment A (SPEC §9): prints the table beside the paper's Table II and "
                    "writes DIR/results.json (one row per controller and speed) and PNG plots.")
    ps.add_argument("--out", required=True, help="output directory for results.json and plots")
    ps.add_argument("--repetitions", type=int, default=5,
                    help="jittered collisions per speed (default 5, as in the paper)")
    ps.add_argument("--seed", type=int, default=0, help="seed of the jitter and noise (default 0)")
    ps.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=CONTROLLERS,
                    help="controllers to compare (default: all)")
    ps.add_argument("--horizon", type=float, default=10.0, help="simulated time [s] (default 10)")
    ps.add_argument("--substeps", type=int, default=4,
                    help="physics sub-steps per 5 ms control period (default 4)")
    ps.add_argument("--latency-steps", type=int, default=3,
                    help="command latency in control periods (default 3)")
    ps.add_argument("--no-plots", action="store_true", help="skip recording and the PNG plots")
    ps.set_defaults(func=_experiment_paper_speeds)

    sim = sub.add_parser("simulate", help="simulate a batch of scenarios from a config file",
                         description="Generate the scenarios of a TOML config (see "
                                     "configs/default.toml), simulate them, print a summary "
                                     "per behaviour and pedestrian type and write "
                                     "DIR/metrics.json.")
    sim.add_argument("--config", default="configs/default.toml",
                     help="run config (default configs/default.toml)")
    sim.add_argument("--out", required=True, help="output directory for metrics.json")
    sim.set_defaults(func=_simulate)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "repetitions", 1) < 1:
        parser.error("--repetitions must be at least 1")
    from jaxslide.model.scenarios import ConfigError

    try:
        return args.func(args)
    except (ConfigError, ValueError) as e:
        print(f"jaxslide: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
