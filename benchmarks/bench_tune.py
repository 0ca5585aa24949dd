"""Gradient tuning against CMA-ES on the same objective, batches and bounds.

For each seed, runs ``jaxslide tune`` with ``method = adam`` and with ``method = cmaes``
(``population`` candidates per generation, each on the same minibatch of the step) from the
config's starting gains, and records the held-out objective (exact mode, the config's
held-out set for that seed) against the scenario-rollouts used. A gradient rollout counts as
one rollout like a forward one (its wall time, about 3× a forward's, is reported beside).

Reported per seed: each method's curve and best held-out objective; the rollouts adam
needed to reach CMA-ES's final best (``adam_rollouts_to_cmaes_best``) and the ratio
``cmaes_rollouts / adam_rollouts_to_cmaes_best`` (the issue's target: at least 5).

The best of several held-out evaluations is an optimistic score, and more so for the run
that makes more of them near the optimum, where the exact objective is rough at the scale of
the differences (0.1–0.5 %). So with ``--test-count`` both methods' selections are also scored
on an independent test set: CMA-ES's final gains, and Adam's selection at every evaluation
that changed it, each paired with CMA-ES's on the same scenarios (difference and standard
error). ``test.adam_rollouts_to_cmaes``: the first point no worse than CMA-ES there;
``..._within_resolution``: no worse by more than RESOLUTION standard errors.

    python benchmarks/bench_tune.py --json benchmarks/results/bench_tune_cpu.json
    python benchmarks/bench_tune.py --quick --json /tmp/t.json      # smoke run

``--rescore REPORT`` runs no tuning: it redoes the test-set comparison of each seed of an
earlier report on ``--test-count`` scenarios, to resolve differences smaller than the first
test set could:

    python benchmarks/bench_tune.py --rescore benchmarks/results/bench_tune_h100.json \
        --test-count 131072 --json benchmarks/results/bench_tune_h100_rescore.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402
from bench_sim import device_info, versions, write_json  # noqa: E402
from jaxslide.config import load_tune_config, with_overrides  # noqa: E402
from jaxslide.tune.tuner import tune  # noqa: E402

#: On the test set, Adam "reaches" CMA-ES within resolution when its mean cost exceeds
#: CMA-ES's by at most this many paired standard errors.
RESOLUTION = 2.0


def _run(config, method, steps, seed, eval_every, population, out):
    config = with_overrides(config, method=method, steps=steps, seed=seed,
                            eval_every=eval_every, checkpoint_every=steps, population=population)
    t0 = time.perf_counter()
    report = tune(config, out, progress=False, log=lambda *_: None)
    seconds = time.perf_counter() - t0
    curves = json.loads((Path(out) / "curves.json").read_text())
    best, running = [], float("inf")
    for c in curves:
        if c["held_out_objective"] is None:
            continue
        improved = c["held_out_objective"] < running
        running = min(running, c["held_out_objective"])
        best.append({"rollouts": c["rollouts"], "held_out": c["held_out_objective"],
                     "best_held_out": running, "improved": improved, "gains": c["gains"]})
    # The tuner's gains are its best held-out evaluation: best_gains scores final_best.
    return {"method": method, "steps": report["steps"], "rollouts": report["rollouts"],
            "seconds": seconds, "curve": best, "final_best": running,
            "final_held_out": report["final_held_out"], "best_gains": report["gains_after"],
            "gains_after": report["gains_after"]}


def test_costs(config, gains: dict, count: int, seed: int, evaluate):
    """Per-scenario costs (N,) of ``gains`` on an independent scenario set: ``count``
    scenarios from a seed stream that neither the minibatches nor the held-out set use.
    evaluate: the jitted eval-mode objective (:func:`jaxslide.tune.objective.make_objective`)."""
    from jaxslide.tune import gains as gain_map
    from jaxslide.tune.streams import TEST_STREAM, scenario_stream

    names = config.settings.gains
    base = config.run.params.controller.sliding.replace(**{n: gains[n] for n in names})
    z = gain_map.to_unconstrained(base, names)
    config = dataclasses.replace(config, settings=dataclasses.replace(config.settings, seed=seed))
    return np.asarray(evaluate(z, scenario_stream(config, TEST_STREAM, count))[1][0], float)


def paired(costs, reference) -> dict:
    """Mean objective of ``costs`` against ``reference`` on the same scenarios: the
    difference and its standard error (paired, over scenarios)."""
    d = np.asarray(costs) - np.asarray(reference)
    return {"objective": float(np.mean(costs)), "difference": float(d.mean()),
            "standard_error": float(d.std(ddof=1) / np.sqrt(len(d)))}


def test_comparison(config, adam, cmaes, count: int, seed: int, evaluate) -> dict:
    """The gains each method would return on an independent test set. Adam's: at every
    evaluation that improved its best held-out score (the tuner's result, had the run
    stopped there), each against CMA-ES's final gains on the same scenarios."""
    start = config.run.params.controller.sliding
    start = {n: float(getattr(start, n)) for n in config.settings.gains}
    reference = test_costs(config, cmaes["best_gains"], count, seed, evaluate)
    curve = []
    for point in adam["curve"]:
        if point["improved"]:
            costs = test_costs(config, point["gains"], count, seed, evaluate)
            curve.append({"rollouts": point["rollouts"], **paired(costs, reference)})
    strict = next((c["rollouts"] for c in curve if c["difference"] <= 0 and c["rollouts"]),
                  None)
    resolved = next((c["rollouts"] for c in curve if c["rollouts"]
                     and c["difference"] <= RESOLUTION * c["standard_error"]), None)
    # The last point that changed the selection is the selection: adam's best gains.
    return {"scenarios": count,
            "start": float(test_costs(config, start, count, seed, evaluate).mean()),
            "adam": curve[-1]["objective"], "cmaes": float(reference.mean()), "adam_curve": curve,
            "adam_rollouts_to_cmaes": strict,
            "adam_rollouts_to_cmaes_within_resolution": resolved,
            "rollout_ratio": cmaes["rollouts"] / strict if strict else None,
            "rollout_ratio_within_resolution": cmaes["rollouts"] / resolved if resolved else None}


def rescore(config, report: dict, count: int, evaluate) -> list[dict]:
    """:func:`test_comparison` of each seed in an earlier ``report`` on ``count`` test
    scenarios of that seed (Adam's selections along its curve against CMA-ES's final)."""
    rows = []
    for row in report["seeds"]:
        t = test_comparison(config, row["adam"], row["cmaes"], count, row["seed"], evaluate)
        rows.append({"seed": row["seed"], "test": t})
        print_test(row["seed"], t)
    return rows


def print_test(seed: int, t: dict):
    """One line for a seed's :func:`test_comparison`."""
    last = t["adam_curve"][-1]
    print(f"seed {seed}: independent test set ({t['scenarios']}): start {t['start']:.4f}, "
          f"adam {t['adam']:.4f}, cmaes {t['cmaes']:.4f}, difference "
          f"{last['difference']:+.4f} ± {last['standard_error']:.4f} (1 SE); adam's selection "
          f"reaches cmaes' after {t['adam_rollouts_to_cmaes']} rollouts, within "
          f"{RESOLUTION:g} SE after {t['adam_rollouts_to_cmaes_within_resolution']}", flush=True)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "tune.toml"))
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--adam-steps", type=int, default=40)
    parser.add_argument("--cmaes-steps", type=int, default=25)
    parser.add_argument("--population", type=int, default=8)
    parser.add_argument("--eval-every", type=int, default=5)
    parser.add_argument("--count", type=int, help="override scenarios per step")
    parser.add_argument("--horizon", type=float, help="override the horizon [s]")
    parser.add_argument("--eval-count", type=int, help="override the held-out set size")
    parser.add_argument("--test-count", type=int, default=2048,
                        help="independent test scenarios for each method's best gains (0: none)")
    parser.add_argument("--quick", action="store_true", help="smoke run: tiny batches")
    parser.add_argument("--rescore", metavar="REPORT",
                        help="no tuning: redo REPORT's test-set comparison on --test-count "
                             "scenarios")
    parser.add_argument("--json", help="write the report here")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.adam_steps, args.cmaes_steps, args.population = [0], 2, 1, 4
        args.count, args.horizon, args.eval_count, args.eval_every = 4, 1.0, 4, 1
        args.test_count = 4
    config = load_tune_config(args.config)
    run = config.run
    if args.count or args.horizon:
        run = dataclasses.replace(
            run, scenarios=dataclasses.replace(run.scenarios, count=args.count or run.scenarios.count),
            sim=dataclasses.replace(run.sim, horizon=args.horizon or run.sim.horizon))
    config = with_overrides(dataclasses.replace(config, run=run), eval_count=args.eval_count)

    import jax

    from jaxslide.tune.objective import eval_sim, evaluation_params, make_objective
    evaluate = jax.jit(make_objective(config, evaluation_params(config), eval_sim(config)))
    if args.rescore:
        earlier = json.loads(Path(args.rescore).read_text())
        if earlier["config"]["horizon"] != config.run.sim.horizon:
            parser.error(f"--rescore: {args.rescore} has horizon {earlier['config']['horizon']} "
                         f"s, this config {config.run.sim.horizon} s (pass --horizon)")
        rows = rescore(config, earlier, args.test_count, evaluate)
        if args.json:
            write_json(args.json, {"benchmark": "jaxslide.tune gradient vs CMA-ES, rescored",
                                   "device": device_info(), "versions": versions(),
                                   "report": args.rescore, "test_count": args.test_count,
                                   "config": earlier["config"],
                                   "seeds": rows}, indent=1)
        return
    seeds = []
    for seed in args.seeds:
        with tempfile.TemporaryDirectory() as tmp:
            adam = _run(config, "adam", args.adam_steps, seed, args.eval_every, args.population,
                        Path(tmp) / "adam")
            cmaes = _run(config, "cmaes", args.cmaes_steps, seed,
                         max(1, args.eval_every // 2), args.population, Path(tmp) / "cmaes")
        reach = next((p["rollouts"] for p in adam["curve"]
                      if p["best_held_out"] <= cmaes["final_best"] and p["rollouts"] > 0), None)
        row = {"seed": seed, "adam": adam, "cmaes": cmaes,
               "adam_rollouts_to_cmaes_best": reach,
               "rollout_ratio": (cmaes["rollouts"] / reach) if reach else None}
        if args.test_count:
            row["test"] = test_comparison(config, adam, cmaes, args.test_count, seed, evaluate)
            print_test(seed, row["test"])
        seeds.append(row)
        write_report(args, config, seeds)  # after every seed: a cut-off run keeps its seeds
        ratio = "not reached" if reach is None else f"{row['rollout_ratio']:.1f}x"
        print(f"seed {seed}: adam best {adam['final_best']:.4f} ({adam['rollouts']} rollouts, "
              f"{adam['seconds']:.0f} s); cmaes best {cmaes['final_best']:.4f} "
              f"({cmaes['rollouts']} rollouts, {cmaes['seconds']:.0f} s); adam reaches cmaes' "
              f"best after {reach} rollouts: {ratio}", flush=True)


def write_report(args, config, seeds):
    report = {
        "benchmark": "jaxslide.tune gradient vs CMA-ES",
        "device": device_info(), "versions": versions(),
        "config": {"file": args.config, "scenarios_per_step": config.run.scenarios.count,
                   "horizon": config.run.sim.horizon, "held_out": config.settings.eval_count,
                   "eval_mode": config.settings.eval_mode, "population": args.population,
                   "adam_steps": args.adam_steps, "cmaes_steps": args.cmaes_steps,
                   "tuned": list(config.settings.gains), "screen": config.settings.screen,
                   "scenario_clip": config.settings.scenario_clip,
                   "schedule": config.settings.schedule,
                   "temperature": float(config.run.params.controller.temperature),
                   "test_count": args.test_count,
                   "learning_rate": config.settings.learning_rate,
                   "sigma": config.settings.sigma},
        "definitions": {
            "best_held_out": "the lowest held-out objective among the evaluations so far",
            "final_best": "best_held_out at the end of the run",
            "adam_rollouts_to_cmaes_best": "the first evaluation at which adam's best_held_out "
                                           "is at most cmaes' final_best",
            "test": "objective of each method's best_held_out gains on an independent set",
            "test.adam_curve": "adam's selection (its best_held_out gains so far) at each "
                               "evaluation that improved it, on the test set: objective, "
                               "difference to cmaes' final gains and its paired standard error",
            "test.adam_rollouts_to_cmaes": "the first such point whose difference is <= 0",
            "test.adam_rollouts_to_cmaes_within_resolution":
                f"the first such point whose difference is <= {RESOLUTION:g} standard errors"},
        "seeds": seeds,
    }
    if args.json:
        write_json(args.json, report, indent=1)


if __name__ == "__main__":
    main()
