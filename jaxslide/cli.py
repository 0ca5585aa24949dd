"""The ``jaxslide`` command line.

    jaxslide experiment paper-speeds --out DIR   Experiment A (SPEC §9) with all controllers
    jaxslide experiment paper-crowd --out DIR    Experiment B (SPEC §9): MDS and VO in a crowd
    jaxslide simulate --config FILE --out DIR    a batch of scenarios from a config file
    jaxslide estimator generate|train|evaluate|predict|import-tflite ...
                                                 the learned contact estimator (SPEC §8)
    jaxslide tune --config FILE --out DIR        gain tuning (gradients or CMA-ES)
    jaxslide sensitivity --config FILE --out DIR d metric / d gain per scenario
    jaxslide render RUN --scenario K --out FILE  top-view animation of one scenario of a run
    jaxslide calibrate plant --config FILE --out DIR   identify the plant from Experiment A
    jaxslide calibrate sensor --config FILE --out DIR  fit the sensor to the published LSTM
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from importlib import metadata
from pathlib import Path

import numpy as np

from jaxslide import grouping, interrupt, startup
from jaxslide.control.sliding_ds import CONTROLLERS, GAIN_RANGES
from jaxslide.control.smooth import MODES, SMOOTH
from jaxslide.config.tune import METHODS
from jaxslide.estimation.estimators import ESTIMATORS
from jaxslide.tune.sensitivity import (DEFAULT_FD_SAMPLES, DEFAULT_GAINS, DEFAULT_HORIZON,
                                       PRECISIONS, SECANT_FRACTION, SECANT_SCALES)


def _experiment_paper_speeds(args) -> int:
    from jaxslide.experiments import paper_speeds as exp
    from jaxslide.simulate import SimConfig, SimParams

    config = SimConfig(horizon=args.horizon, substeps=args.substeps,
                       latency_steps=args.latency_steps, record=not args.no_plots)
    estimators = {name: _estimator_weights(name, args.estimator_weights, args.svr)
                  for name in dict.fromkeys(args.estimators)}
    from jaxslide.model.plant_file import read_plants

    # A plant file's loop latency replaces --latency-steps.
    plant, config = read_plants(args.plant, SimParams().plant, config)
    params = SimParams(plant=plant)
    rows, results = exp.run_paper_speeds(repetitions=args.repetitions, seed=args.seed,
                                         controllers=tuple(args.controllers), config=config,
                                         estimators=estimators, params=params)
    print("Experiment A: contact control at several speeds (SPEC §9), "
          f"{args.repetitions} repetitions per speed, seed {args.seed}")
    print(exp.format_table(rows))
    out = Path(args.out)
    print(f"\nwrote {exp.write_results(rows, out)}")
    if not args.no_plots:
        gains = SimParams().controller.sliding
        for p in exp.plot_results(results, out, args.repetitions,
                                  force_limit=float(gains.force_limit),
                                  activation_force=float(gains.activation_force)):
            print(f"wrote {p}")
    return 0


def _experiment_paper_crowd(args) -> int:
    from jaxslide.experiments import paper_crowd as exp

    exp.check_request(args.repetitions, args.horizon, args.example, args.gif_fps)
    from jaxslide.model.params import PlantParams
    from jaxslide.model.plant_file import read_plants
    from jaxslide.simulate import SimConfig

    plant, loop = read_plants(args.plant, PlantParams(), SimConfig()) if args.plant else (None,
                                                                                        None)
    runs = exp.method_runs(args.repetitions, args.seed, args.horizon,  # validated: no work yet
                           plant=plant, latency_steps=loop and loop.latency_steps)
    scenarios, runs, results = exp.run_paper_crowd(args.repetitions, args.seed, args.horizon,
                                                   runs=runs)
    example = exp.choose_example(results) if args.example is None else args.example
    settings = {"repetitions": args.repetitions, "seed": args.seed, "horizon": args.horizon,
                "speed": exp.PAPER_SPEED,
                "adversary_fraction": exp.CROWD_SCENARIOS["adversary_fraction"],
                "example": example}
    report = exp.build_report(scenarios, runs, results, settings)
    print("Experiment B: the sliding DS behind modulated-DS autonomy and VO driver assist "
          f"(SPEC §9), {args.repetitions} crowd scenarios with the adversary, seed {args.seed}, "
          f"{args.horizon:g} s")
    print(exp.format_table(report))
    print(f"\ncompared with: {exp.COMPARISON}")
    out = Path(args.out)
    print(f"\nwrote {exp.write_results(report, out)}")
    folders = exp.write_run_folders(runs, results, out)
    for folder in folders.values():
        print(f"wrote {folder / 'config.json'} (jaxslide render {folder} --scenario K)")
    if not args.no_plots:
        print(f"wrote {exp.plot_paths(scenarios, runs, results, example, out)}")
        print(f"wrote {exp.plot_forces(runs, results, example, out)}")
    if args.gif != "none":
        gif = exp.write_animation(args.gif, runs[args.gif][1], results[args.gif], scenarios,
                                  example, out / f"{args.gif}_run.gif", args.gif_fps)
        print(f"wrote {gif} (scenario {example})")
    return 0


def _estimator_weights(name, lstm_file, svr_prefix):
    """SimParams.estimator for estimator ``name`` from the command-line files."""
    if name == "lstm":
        if lstm_file is None:
            raise ValueError("--estimators lstm needs --estimator-weights FILE (from "
                             "'jaxslide estimator train' or 'import-tflite')")
        from jaxslide.estimation.lstm import load_weights
        return load_weights(lstm_file)
    if name == "svr":
        if svr_prefix is None:
            raise ValueError("--estimators svr needs --svr PREFIX (e.g. DIR/svr from "
                             "'jaxslide estimator train')")
        from jaxslide.estimation.svr import load_svr
        return load_svr(svr_prefix)
    return None


def _summarise(metrics, scenarios) -> list[dict]:
    """Mean of every metric per behaviour × pedestrian type (non-empty cells)."""
    from jaxslide.metrics import METRIC_NAMES

    cells = grouping.cross(grouping.by_behaviour(scenarios), grouping.by_pedestrian(scenarios))
    return grouping.group_rows(cells, {k: np.asarray(getattr(metrics, k)).astype(float)
                                       for k in METRIC_NAMES})


#: The metrics in the ``simulate`` summary (units from their Metrics fields).
SIMULATE_COLUMNS = ("peak_force", "mean_force", "transient_time", "progress", "frozen_time",
                    "time_above_quasi_static", "secondary_collisions", "bystander_collisions")


def _with_mjcf(sim, mjcf):
    """``sim`` (SimConfig) on the MJX backend with the robot MJCF ``mjcf`` (``--mjcf``; None:
    unchanged). The file is read and checked now (SimConfig's own check)."""
    import dataclasses

    if mjcf is None:
        return sim
    return dataclasses.replace(sim, backend="mjx", mjcf=str(Path(mjcf).resolve()))


def _load_run(args):
    """(RunConfig, recorded tables) of ``--config`` with ``--mjcf`` and ``--plant`` applied,
    the tables recording both (simulate and safety)."""
    import dataclasses

    from jaxslide.config import load_run_config

    run = load_run_config(args.config)
    run = dataclasses.replace(run, sim=_with_mjcf(run.sim, args.mjcf))
    return _with_plant(run, args.plant, _record_mjcf(_run_source(args.config), run.sim))


def _record_mjcf(source: dict, sim) -> dict:
    """The recorded config tables ``source`` with ``sim``'s backend and robot file (so that a
    run folder re-simulates with the robot it ran, ``--mjcf`` included)."""
    if sim.mjcf:
        source.setdefault("simulation", {}).update(backend=sim.backend, mjcf=sim.mjcf)
    return source


def _add_mjcf_argument(parser) -> None:
    parser.add_argument("--mjcf", metavar="FILE",
                        help="simulate on the MJX backend with this robot MJCF (the names it "
                             "needs: README, 'A robot of your own')")


def _add_plant_argument(parser) -> None:
    parser.add_argument("--plant", action="append", default=[], metavar="FILE",
                        help="a plant file (JSON: README, 'Plant files'; e.g. a calibration's "
                             "plant.json or sensor.json) applied on top of the config's "
                             "[plant]; repeat to apply several in order")


def _with_plant(run, files, source: dict | None = None):
    """``run`` (RunConfig) with the plant files ``files`` (``--plant``) applied in order, all
    read and checked now; and the recorded tables ``source`` with the resulting plant spelled
    out under [plant] (so that a run folder re-simulates with the plant it ran)."""
    import dataclasses

    from jaxslide.model.plant_file import LOOP_TABLE, plant_to_dict, read_plants

    if not files:
        return run, source
    plant, sim = read_plants(files, run.params.plant, run.sim)
    run = dataclasses.replace(run, params=run.params.replace(plant=plant), sim=sim)
    if source is not None:
        simulation = {k: v for k, v in source.get("simulation", {}).items()
                      if k != "latency_steps"}
        source = {**source, "simulation": simulation,
                  "plant": {**plant_to_dict(plant), LOOP_TABLE: {
                      "latency_steps": sim.latency_steps}}}
    return run, source


def _run_source(config_file) -> dict:
    """The run config file's tables as read, for ``config.json``, with the estimator's files
    (``simulation.estimator_weights``, ``simulation.svr``) made absolute: they are relative to
    the config file's folder, and ``jaxslide render`` reads them back from the run folder."""
    from jaxslide.config import read_toml
    from jaxslide.config.run import ESTIMATOR_FILES

    source = read_toml(config_file)
    simulation = source.get("simulation")
    if isinstance(simulation, dict):
        base = Path(config_file).parent
        for field in (*ESTIMATOR_FILES, "mjcf"):
            if isinstance(simulation.get(field), str):
                simulation[field] = str((base / simulation[field]).resolve())
    plant = source.get("plant")
    if isinstance(plant, dict) and isinstance(plant.get("file"), str):
        plant["file"] = str((Path(config_file).parent / plant["file"]).resolve())
    return json.loads(json.dumps(source, default=str))


def _simulate(args) -> int:
    import jax

    from jaxslide.metrics import METRIC_NAMES, METRIC_UNITS
    from jaxslide.model.scenarios import generate_scenarios
    from jaxslide.simulate import simulate

    run, source = _load_run(args)
    scenarios = generate_scenarios(run.scenarios)
    result = jax.device_get(simulate(run.params, scenarios, run.sim))
    rows = _summarise(result.metrics, scenarios)
    print(f"{scenarios.size} scenarios, controller {run.params.controller.kind} "
          f"({run.params.controller.mode}), horizon {run.sim.horizon} s; means per group")
    print(grouping.format_columns(rows, ["behaviour", "pedestrian", "count"]
                                  + [(k, METRIC_UNITS[k]) for k in SIMULATE_COLUMNS]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    per_scenario = {k: np.asarray(getattr(result.metrics, k)).astype(float).tolist()
                    for k in METRIC_NAMES}
    (out / "metrics.json").write_text(json.dumps({"summary": rows, "per_scenario": per_scenario},
                                                 indent=1))
    # The run config as read, so that the folder can be re-simulated (jaxslide render).
    (out / "config.json").write_text(json.dumps(
        {"source": source, "config_file": str(Path(args.config).resolve()),
         "devices": startup.device_summary()}, indent=2) + "\n")
    for name in ("metrics.json", "config.json"):
        print(f"wrote {out / name}")
    return 0


def _estimator_generate(args) -> int:
    from jaxslide.estimation import calibration

    config = calibration.load_calibration_config(args.config)
    splits = calibration.generate_calibration(config)
    calibration.write_calibration(Path(args.out), splits, config)
    for name, data in splits.items():
        print(f"{name:<14} {data.measured.shape[0]:>9} samples  {len(data.profile):>5} sequences")
    print(f"wrote {args.out}")
    return 0


def _estimator_train(args) -> int:
    from jaxslide.estimation import train

    config = train.load_train_config(args.config)
    summary = train.train(config, args.out, resume=args.resume, progress=not args.no_progress)
    for name, n in summary["samples"].items():
        print(f"{name:<14} {n:>9} samples")
    print(f"LSTM: {summary['epochs']} epochs in {summary['lstm_seconds']:.1f} s, best "
          f"validation loss {summary['best_validation_loss']:.5f}")
    if "svr_seconds" in summary:
        print(f"SVR baseline: fitted in {summary['svr_seconds']:.1f} s, kernel scales "
              f"{summary['svr_kernel_scales']}")
    print(f"wrote {Path(args.out) / 'lstm.npz'}")
    return 0


def _estimator_evaluate(args) -> int:
    from jaxslide.estimation import dataset, evaluate

    splits = {}
    if args.data:
        splits.update(dataset.load_splits(args.data))
    for path in args.matlab or ():
        splits[f"matlab:{Path(path).stem}"] = dataset.load_matlab(path)
    if not splits:
        raise ValueError("give --data DIR and/or --matlab FILE to evaluate on")
    lstm_weights = svr_model = None
    if args.weights:
        from jaxslide.estimation.lstm import load_weights
        lstm_weights = load_weights(args.weights)
    if args.svr:
        from jaxslide.estimation.svr import load_svr
        svr_model = load_svr(args.svr)
    rows = evaluate.evaluate(splits, evaluate.model_functions(lstm_weights, svr_model),
                             timing=not args.no_timing)
    print("Table I layout: estimation error (estimate - applied), mean ± std")
    print(evaluate.format_table(rows))
    if args.json:
        evaluate.write_json(args.json, rows)
        print(f"wrote {args.json}")
    return 0


def _estimator_predict(args) -> int:
    from jaxslide.estimation import predict
    from jaxslide.estimation.lstm import load_weights

    weights = load_weights(args.weights)
    log = predict.read_log(args.input)
    estimates = predict.predict_log(weights, log)
    predict.write_estimates(args.out, estimates)
    print(f"{log.shape[0]} samples -> wrote {args.out}")
    return 0


def _estimator_import_tflite(args) -> int:
    from jaxslide.estimation import tflite_import

    tflite_import.import_tflite_to_file(args.path, args.out)
    print(f"wrote {args.out}")
    return 0


def _tune(args) -> int:
    import dataclasses

    from jaxslide.config import load_tune_config, with_overrides
    from jaxslide.tune.tuner import tune

    config = with_overrides(load_tune_config(args.config), method=args.method, steps=args.steps,
                            hard_set=args.hard_set)
    if args.mjcf is not None:
        run = dataclasses.replace(config.run, sim=_with_mjcf(config.run.sim, args.mjcf))
        config = dataclasses.replace(config, run=run,
                                     source=_record_mjcf(dict(config.source), run.sim))
    if args.plant:
        run, source = _with_plant(config.run, args.plant, dict(config.source))
        config = dataclasses.replace(config, run=run, source=source)
    s = config.settings
    print(f"tuning {', '.join(s.gains)} with {s.method}: {s.steps} steps of "
          f"{config.run.scenarios.count} scenarios, {config.run.sim.horizon} s horizon, "
          f"held-out set of {s.eval_count}")
    report = tune(config, args.out, resume=args.resume, progress=not args.no_progress)
    print(f"\n{report['rollouts']} scenario rollouts in {report['seconds']:.1f} s")
    for name in ("gains.json", "report.json", "curves.json", "curves.png", "config.json"):
        print(f"wrote {Path(args.out) / name}")
    return 0


def _add_tune_parser(sub):
    tu = sub.add_parser(
        "tune", help="tune the sliding-DS gains over batches of collision scenarios",
        description="Tune M, lambda_n, F_n, xi_max (and optionally lambda_t, F_a) by gradients "
                    "through the batched simulation (or CMA-ES); prints before/after tables "
                    "on a held-out set and writes gains.json, report.json, curves.json/png.")
    tu.add_argument("--config", default="configs/tune.toml",
                    help="tuning config (default configs/tune.toml)")
    tu.add_argument("--out", required=True, help="output directory")
    tu.add_argument("--method", choices=METHODS, help="override tune.method")
    tu.add_argument("--steps", type=int, help="override tune.steps")
    tu.add_argument("--hard-set", metavar="FILE",
                    help="override tune.hard_set: add the scenarios of FILE (worst.json of "
                         "jaxslide falsify) to every training batch")
    tu.add_argument("--resume", action="store_true",
                    help="continue from DIR/checkpoint.npz (same config)")
    tu.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_mjcf_argument(tu)
    _add_plant_argument(tu)
    tu.set_defaults(func=_tune)


def _sensitivity(args) -> int:
    import dataclasses
    import time

    from jaxslide.config import load_run_config
    from jaxslide.model.scenarios import generate_scenarios
    from jaxslide.tune import sensitivity as sens

    if args.fd_samples < 0:
        raise ValueError(f"--fd-samples = {args.fd_samples} must be at least 0")
    if not 0.0 <= args.secant_fraction <= 0.5:
        raise ValueError(f"--secant-fraction = {args.secant_fraction} is outside [0, 0.5]")
    run, _ = _with_plant(load_run_config(args.config), args.plant)
    try:
        gains = sens.check_gains(args.gains, run.sim.planner)
    except ValueError as e:
        raise ValueError(f"--gains: {e}") from None
    scenario_config = run.scenarios
    if args.count is not None:
        scenario_config = dataclasses.replace(scenario_config, count=args.count)
    sim = dataclasses.replace(_with_mjcf(run.sim, args.mjcf), horizon=args.horizon,
                              record=False, remat=False)
    params = run.params.replace(controller=run.params.controller.replace(mode=args.mode))
    if params.controller.kind != "sliding_ds":
        print(f"note: controller kind {params.controller.kind!r} does not use every sliding "
              "gain; their derivatives are 0")
    if args.secant_fraction:
        try:
            sens.secant_units(sens.gain_vector(params, gains), gains, sim.planner,
                              args.secant_scale)
        except ValueError as e:
            raise ValueError(f"--secant-scale: {e}") from None
    scenarios = generate_scenarios(scenario_config)
    t0 = time.perf_counter()
    report = sens.run_study(params, scenarios, sim, gains, fd_samples=args.fd_samples,
                       secant_fraction=args.secant_fraction, secant_scale=args.secant_scale,
                       angle_range=scenario_config.impact_angle_range,
                       per_scenario=args.per_scenario, precision=args.precision)
    report["config"]["config_file"] = str(args.config)
    report["config"]["seed"] = scenario_config.seed
    report["timing"]["total_s"] = time.perf_counter() - t0
    print(f"sensitivity of {len(report['metrics'])} metrics to {len(gains)} gains: "
          f"{scenarios.size} scenarios, {sim.horizon} s, {params.controller.kind} "
          f"({args.mode}, temperature {float(params.controller.temperature):g}, "
          f"{args.precision}); "
          f"forward-mode Jacobian {report['timing']['jacobian_s']:.2f} s "
          f"(one forward pass {report['timing']['forward_s']:.2f} s)")
    print(sens.format_table(report))
    fd = report.get("finite_differences")
    if fd:
        print(f"FD: central differences, relative step {fd['step']:g}, float64, on "
              f"{len(fd['indices'])} scenarios; 'ok' = fraction within relative error "
              f"{fd['tolerance']:g}, 'med' = median relative error")
    piecewise = [m for m in sens.KEY_METRICS if m in report["piecewise_constant_metrics"]]
    if piecewise:
        print(f"{', '.join(piecewise)}: piecewise constant in the gains (derivative 0); "
              "plots show the secant")
    if report.get("secant_check"):
        print(f"dM/dg: derivative of the metric as computed (smooth_*: the smooth statistic, "
              f"whose phase moves with the gains); secant: ±{args.secant_fraction:g} of each "
              f"gain's {'value' if args.secant_scale == 'gain' else 'range'}, of the same "
              f"metric; exact sec.: of the smooth statistic's exact "
              f"counterpart; holds to: the largest step (of {sens.LADDER_STEPS}, FD scale to "
              f"the secant's) at which the batch-mean derivative and secant agree within "
              f"{sens.SECANT_TOLERANCE:g}; * rough: read the secant for a change of that size")
        rough = sens.rough_pairs(report)
        key = {m: g for m, g in rough.items() if m in sens.KEY_METRICS}
        print(f"rough pairs: {sum(len(g) for g in rough.values())} of "
              f"{len(report['metrics']) * len(gains)}; of the key metrics: "
              + ("; ".join(f"{m} vs {', '.join(g)}" for m, g in key.items()) or "none"))
    for path in sens.write_study(report, args.out, plots=not args.no_plots):
        print(f"wrote {path}")
    return 0


def _add_sensitivity_parser(sub):
    p = sub.add_parser(
        "sensitivity", help="per-scenario derivatives of every metric with respect to the gains",
        description="Forward-mode derivatives (and elasticities) of each SPEC §7 metric with "
                    "respect to the sliding-DS gains, per scenario, aggregated by speed, "
                    "impact angle, pedestrian type and behaviour, checked against central "
                    "finite differences (float64, smooth and exact modes) on a sample, and "
                    "against secants from the FD step up to --secant-fraction of each "
                    "gain's range or value (--secant-scale; the pairs that disagree are "
                    "flagged rough). "
                    "Writes DIR/sensitivity.json, DIR/heatmap_<metric>.png and DIR/bars.png.")
    p.add_argument("--config", default="configs/default.toml",
                   help="run config (default configs/default.toml)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--count", type=int, help="number of scenarios (default: the config's)")
    p.add_argument("--gains", nargs="+", default=list(DEFAULT_GAINS), metavar="GAIN",
                   help=f"sliding gains to differentiate by (default {' '.join(DEFAULT_GAINS)};"
                        f" any of {', '.join(GAIN_RANGES)}), and the config's planner "
                        f"parameters as planner.FIELD (e.g. planner.safety_margin with "
                        f"planner = \"modulated_ds\"; README, 'Sensitivity studies')")
    p.add_argument("--fd-samples", type=int, default=DEFAULT_FD_SAMPLES,
                   help=f"scenarios checked against finite differences (default "
                        f"{DEFAULT_FD_SAMPLES}; 0: no check)")
    p.add_argument("--horizon", type=float, default=DEFAULT_HORIZON,
                   help=f"simulated time [s] (default {DEFAULT_HORIZON:g}; replaces the "
                        "config's)")
    p.add_argument("--mode", choices=MODES, default=SMOOTH,
                   help="controller mode of the study (default smooth; replaces the "
                        "config's). The finite-difference check runs both modes")
    p.add_argument("--secant-fraction", type=float, default=SECANT_FRACTION,
                   help=f"secant step as a fraction of each gain's range or value (default "
                        f"{SECANT_FRACTION:g}; 0: no secant)")
    p.add_argument("--secant-scale", choices=SECANT_SCALES, default=SECANT_SCALES[0],
                   help="what --secant-fraction is a fraction of: each gain's SPEC §4 range "
                        "(default; the same step at every operating point) or its value "
                        "(gain: the relative change made by hand; a gain at 0 has none)")
    p.add_argument("--precision", choices=PRECISIONS, default=PRECISIONS[0],
                   help="float precision (default float64: float32 derivatives of contact "
                        "runs are off by more than 1 %% in many scenarios)")
    p.add_argument("--per-scenario", action="store_true",
                   help="also write the per-scenario metrics, Jacobians and elasticities")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    _add_mjcf_argument(p)
    _add_plant_argument(p)
    p.set_defaults(func=_sensitivity)


def _safety(args) -> int:
    import dataclasses

    import jax

    from jaxslide.safety import run as safety
    from jaxslide.safety.report import TABLE_EVENTS, estimate
    from jaxslide.safety.sampling import Proposal

    run, source = _load_run(args)
    if args.seed is not None:
        run = dataclasses.replace(run, scenarios=dataclasses.replace(run.scenarios,
                                                                     seed=args.seed))
    shape = {k: getattr(args, k) for k in ("defensive", "speed_tilt", "angle_width",
                                           "adversarial_share")}
    given = [f"--{k.replace('_', '-')}" for k, v in shape.items() if v is not None]
    if given and not args.importance:
        raise ValueError(f"{', '.join(given)}: proposal settings need --importance")
    proposal = None
    if args.importance:
        proposal = Proposal(**{("adversarial" if k == "adversarial_share" else k): v
                               for k, v in shape.items() if v is not None})
    count, chunk = safety.default_size(jax.default_backend())
    count = args.count if args.count is not None else count
    settings = safety.SafetySettings(
        count=count, chunk=min(args.chunk if args.chunk is not None else chunk, count),
        proposal=proposal, confidence=args.confidence,
        horizon=args.horizon if args.horizon is not None else run.sim.horizon)
    sets = safety.gain_sets(args.gains, run.params)
    print(f"safety: {settings.count:,} scenarios in chunks of {settings.chunk:,}, "
          f"{settings.horizon:g} s, {'importance' if proposal else 'plain'} sampling; gain "
          f"sets {', '.join(s.label for s in sets)} (controller mode exact)")
    doc = safety.run_safety(run, sets, settings, args.out, source=source, resume=args.resume,
                            progress=not args.no_progress)
    rows = [{"gain set": label, "n": r["overall"]["n"],
             **{TABLE_EVENTS[e]: "{:.2e} [{:.1e}, {:.1e}]".format(*estimate(r["overall"], e))
                for e in TABLE_EVENTS}}
            for label, r in doc["results"].items()]
    print(grouping.format_columns(rows, ["gain set", "n"] + list(TABLE_EVENTS.values())))
    if doc["differences"]:
        print("differences A - B on the same scenarios [Newcombe's paired bounds]:")
        rows = [{"A - B": f"{d['a']} - {d['b']}",
                 **{TABLE_EVENTS[e]: "{:+.2e} [{:+.1e}, {:+.1e}]".format(
                     *(d["overall"]["events"][e][k] for k in ("difference", "lo", "hi")))
                    for e in TABLE_EVENTS}}
                for d in doc["differences"]]
        print(grouping.format_columns(rows, ["A - B"] + list(TABLE_EVENTS.values())))
    print(f"{doc['rollouts']:,} rollouts in {doc['seconds']:.1f} s")
    for path in [Path(args.out) / safety.RESULT] + [Path(p) for p in doc["files"]]:
        print(f"wrote {path}")
    return 0


def _add_safety_parser(sub) -> None:
    from jaxslide.safety.run import NAMED_SETS
    from jaxslide.safety.sampling import Proposal

    d = Proposal()
    p = sub.add_parser(
        "safety", help="ISO/TS 15066 exceedance probabilities of gain sets, with bounds",
        description="Simulate N scenarios of the config's distribution (in chunks; memory "
                    "does not grow with N) under each gain set, and count per pedestrian "
                    "type, behaviour, speed and impact angle how often the force exceeds the "
                    "lower-leg limits (transient 260 N, quasi-static 130 N, in the sliding "
                    "phase), hits a bystander or the hull, or the robot freezes, with exact "
                    "Clopper-Pearson bounds and paired differences between the sets. Writes "
                    "DIR/safety.json, report.pdf and report.png (README, 'Safety evidence').")
    p.add_argument("--config", default="configs/default.toml",
                   help="run config (default configs/default.toml)")
    p.add_argument("--gains", nargs="+", default=["paper"], metavar="[LABEL=]SOURCE",
                   help=f"gain sets, each {', '.join(NAMED_SETS)} or a gains.json (or a "
                        f"tuning run's folder); default paper")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--count", type=int,
                   help="scenarios (default 1,048,576 on a GPU, 8192 on the CPU)")
    p.add_argument("--chunk", type=int,
                   help="scenarios per chunk (default 131,072 on a GPU, 2048 on the CPU)")
    p.add_argument("--horizon", type=float, help="simulated time [s] (default: the config's)")
    p.add_argument("--seed", type=int, help="scenario seed (default: the config's)")
    p.add_argument("--confidence", type=float, default=0.95,
                   help="confidence level of every interval (default 0.95)")
    p.add_argument("--importance", action="store_true",
                   help="importance sampling: speed, impact angle and behaviour from a "
                        "defensive mixture concentrated on fast, central, adversarial impacts")
    p.add_argument("--defensive", type=float,
                   help=f"share of draws from the config's distribution (default {d.defensive})")
    p.add_argument("--speed-tilt", type=float,
                   help=f"exponential tilt towards the fastest speed (default {d.speed_tilt})")
    p.add_argument("--angle-width", type=float,
                   help=f"width of the impact angle about 0 [rad] (default {d.angle_width})")
    p.add_argument("--adversarial-share", type=float,
                   help=f"proposal probability of an adversarial pedestrian (default "
                        f"{d.adversarial})")
    p.add_argument("--resume", action="store_true",
                   help="continue from DIR/checkpoint.npz (same run; --count may be larger)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_mjcf_argument(p)
    _add_plant_argument(p)
    p.set_defaults(func=_safety)


def _add_estimator_parser(sub):
    est = sub.add_parser("estimator", help="the learned contact estimator (SPEC §8)")
    est_sub = est.add_subparsers(dest="estimator_command", required=True)

    gen = est_sub.add_parser(
        "generate", help="generate calibration data from the simulated bumper",
        description="The paper's calibration procedure on the simulated bumper: writes "
                    "DIR/train.npz, validation.npz, test_<profile>.npz and metadata.json.")
    gen.add_argument("--config", default="configs/calibration.toml",
                     help="calibration config (default configs/calibration.toml)")
    gen.add_argument("--out", required=True, help="output directory")
    gen.set_defaults(func=_estimator_generate)

    tr = est_sub.add_parser(
        "train", help="train the LSTM (and the SVR baseline)",
        description="Train the paper's LSTM with optax (Huber loss) and fit the SVR "
                    "baseline; writes DIR/lstm.npz, DIR/svr_*.npz, history and checkpoint.")
    tr.add_argument("--config", default="configs/estimator.toml",
                    help="training config (default configs/estimator.toml)")
    tr.add_argument("--out", required=True, help="output directory")
    tr.add_argument("--resume", action="store_true",
                    help="continue from DIR/checkpoint.npz (same config)")
    tr.add_argument("--no-progress", action="store_true", help="no progress bar")
    tr.set_defaults(func=_estimator_train)

    ev = est_sub.add_parser(
        "evaluate", help="the paper's Table I: error mean ± std per axis and split",
        description="Evaluate the raw sensor, the SVR and the LSTM on calibration data; "
                    "prints the Table I layout and writes it as JSON rows.")
    ev.add_argument("--data", help="calibration data directory (train.npz, test_*.npz, ...)")
    ev.add_argument("--matlab", nargs="+", metavar="FILE",
                    help="also evaluate on the paper's MATLAB calibration files")
    ev.add_argument("--weights", help="LSTM weights file")
    ev.add_argument("--svr", metavar="PREFIX", help="SVR models PREFIX_{Fx,Fy,Tz}.npz")
    ev.add_argument("--json", metavar="FILE", help="write the rows as JSON")
    ev.add_argument("--no-timing", action="store_true", help="skip the per-sample timing")
    ev.set_defaults(func=_estimator_evaluate)

    pr = est_sub.add_parser(
        "predict", help="estimate (Fx, Fy, Mz) for a recorded raw sensor log",
        description="Read an N x 6 raw F/T log (.npy or CSV, offset removed, 200 Hz) and "
                    "write N x 3 estimates (.npy or CSV), with the robot's 6-sample windows "
                    "(zeros before the log starts).")
    pr.add_argument("--weights", required=True, help="LSTM weights file")
    pr.add_argument("--input", required=True, help="raw sensor log (.npy or .csv)")
    pr.add_argument("--out", required=True, help="output file (.npy or .csv)")
    pr.set_defaults(func=_estimator_predict, out_is_file=True)

    im = est_sub.add_parser(
        "import-tflite", help="import the paper's published TFLite model",
        description="Read the published qolo_bumper_lstm.tflite (no TensorFlow needed) and "
                    "write its weights in jaxslide's format.")
    im.add_argument("path", help="the .tflite file")
    im.add_argument("--out", required=True, help="output weights file (.npz)")
    im.set_defaults(func=_estimator_import_tflite, out_is_file=True)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxslide",
        description="Differentiable batched simulation of sliding-DS contact control "
                    "(Paez-Granados et al., ICRA 2022).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {version()}")
    parser.add_argument(
        "--cpu-devices", metavar="N|auto", default=None,
        help="split the host CPU into N XLA devices, the scenario batches split over them "
             f"(default: ${startup.CPU_DEVICES_ENV} or 'auto', one per core; 1: off; GPU runs "
             "are unchanged)")
    parser.add_argument(
        "--compile-cache", metavar="DIR|off", default=None,
        help="JAX's persistent compilation cache, so that a repeated run skips compiling "
             f"(default: ${startup.CACHE_ENV}, else $JAX_COMPILATION_CACHE_DIR, else "
             f"{startup.default_cache_dir()}; 'off': none)")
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
    ps.add_argument("--estimators", nargs="+", default=["ideal"], choices=list(ESTIMATORS),
                    help="contact estimators between sensor and controller, each run with "
                         "every controller (default: ideal)")
    ps.add_argument("--estimator-weights", metavar="FILE",
                    help="LSTM weights for --estimators lstm (jaxslide estimator train or "
                         "import-tflite)")
    ps.add_argument("--svr", metavar="PREFIX",
                    help="SVR models PREFIX_{Fx,Fy,Tz}.npz for --estimators svr")
    _add_plant_argument(ps)
    ps.set_defaults(func=_experiment_paper_speeds)

    from jaxslide.experiments.paper_crowd import (DEFAULT_GIF_FPS, DEFAULT_HORIZON,
                                                  DEFAULT_REPETITIONS, METHODS)
    pc = exp_sub.add_parser(
        "paper-crowd",
        help="Experiment B: modulated DS (F_n 45 N) and VO driver assist (F_n 30 N) at "
             "0.65 m/s through a crowd with an invisible adversary",
        description="Experiment B (SPEC §9): both modes on the same crowd scenarios "
                    "(configs/crowd.toml with the adversary in every one); prints the "
                    "comparison beside the paper's numbers and findings and writes "
                    "DIR/results.json, DIR/runs/{mds,vo}/config.json (for jaxslide render), "
                    "DIR/paths.png, DIR/force_vs_time.png and an animation DIR/mds_run.gif.")
    pc.add_argument("--out", required=True, help="output directory")
    pc.add_argument("--repetitions", type=int, default=DEFAULT_REPETITIONS,
                    help=f"crowd scenarios per method, the same for both (default "
                         f"{DEFAULT_REPETITIONS}; the paper recorded 3)")
    pc.add_argument("--seed", type=int, default=0, help="seed of the scenarios (default 0)")
    pc.add_argument("--horizon", type=float, default=DEFAULT_HORIZON,
                    help=f"simulated time [s] (default {DEFAULT_HORIZON:g})")
    pc.add_argument("--example", type=int, metavar="K",
                    help="scenario drawn in the plots and the animation (default: the first "
                         "in which both methods made contact and settled)")
    pc.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    pc.add_argument("--gif", default="mds", choices=[*METHODS, "none"],
                    help="the method whose example run is animated (default mds; none: no "
                         "animation)")
    pc.add_argument("--gif-fps", type=int, default=DEFAULT_GIF_FPS,
                    help=f"frames per second of the animation (default {DEFAULT_GIF_FPS})")
    _add_plant_argument(pc)
    pc.set_defaults(func=_experiment_paper_crowd)

    sim = sub.add_parser("simulate", help="simulate a batch of scenarios from a config file",
                         description="Generate the scenarios of a TOML config (see "
                                     "configs/default.toml), simulate them, print a summary "
                                     "per behaviour and pedestrian type and write "
                                     "DIR/metrics.json and DIR/config.json (the config as "
                                     "read, for jaxslide render).")
    sim.add_argument("--config", default="configs/default.toml",
                     help="run config (default configs/default.toml)")
    sim.add_argument("--out", required=True,
                     help="output directory for metrics.json and config.json")
    _add_mjcf_argument(sim)
    _add_plant_argument(sim)
    sim.set_defaults(func=_simulate)
    _add_estimator_parser(sub)
    _add_tune_parser(sub)
    _add_sensitivity_parser(sub)
    _add_safety_parser(sub)
    _add_export_parser(sub)
    _add_hil_parser(sub)
    _add_render_parser(sub)
    cal = sub.add_parser("calibrate", help="identify the plant or the bumper sensor from the "
                                           "paper's measurements")
    cal_sub = cal.add_subparsers(dest="calibrate", required=True)
    from jaxslide.identify import plant_run as identify_plant
    from jaxslide.identify import sensor as identify_sensor
    identify_plant.add_parser(cal_sub)
    identify_sensor.add_parser(cal_sub)
    from jaxslide.safety import falsify
    falsify.add_parser(sub)
    return parser


def _hil(args) -> int:
    import json

    from jaxslide.hil import HilScenario, run_hil

    scenario = HilScenario(speed=args.speed, angle=args.angle, behaviour=args.behaviour,
                           pedestrian=args.pedestrian, horizon=args.horizon, seed=args.seed)
    summary = run_hil(args.bundle, scenario, args.out, mode=args.mode, fault=args.fault,
                      fault_at=args.fault_at, compare=not args.no_compare, plant=args.plant)
    keys = ("plant", "hil", "jax_backend", "jax", "differences", "runtime_exit_code",
            "periods_to_zero_command", "periods_to_stopped", "log_cycles", "plant_period_ms")
    print(json.dumps({k: summary[k] for k in keys if k in summary}, indent=1))
    print(f"wrote {Path(args.out) / 'hil.json'}, trace.npz and runtime.jsonl")
    return 0


def _add_hil_parser(sub) -> None:
    from jaxslide.hil import FAULTS, MODES, PLANTS

    h = sub.add_parser(
        "hil", help="hardware in the loop: the robot's runtime process on a simulated Qolo",
        description="Run the runtime (jaxslide-runtime run, its own process, the real serial "
                    "driver on a pseudo-terminal, the real DAC encoding) against a simulated "
                    "Qolo in one collision (the planar plant, or MuJoCo's C engine with "
                    "--plant mujoco), optionally with a fault injected; compare with the JAX "
                    "simulation of the same scenario on the same model (planar or MJX); write "
                    "DIR/hil.json, trace.npz and the runtime's log.")
    h.add_argument("--bundle", required=True,
                   help="a bundle from 'jaxslide export', or 'paper' for the paper's gains")
    h.add_argument("--speed", type=float, default=1.0, help="approach speed [m/s] (default 1)")
    h.add_argument("--angle", type=float, default=0.5236,
                   help="contact angle on the bumper [rad] (default π/6)")
    h.add_argument("--behaviour", default="static", help="static, walking or adversarial")
    h.add_argument("--pedestrian", default="adult", help="adult or child")
    h.add_argument("--horizon", type=float, default=8.0, help="scenario length [s] (default 8)")
    h.add_argument("--seed", type=int, default=0, help="sensor noise and offset seed")
    h.add_argument("--mode", default="lockstep", choices=MODES,
                   help="lockstep (deterministic) or realtime (default lockstep)")
    h.add_argument("--plant", default="planar",
                   help=f"the simulated robot: {' or '.join(PLANTS)} (MuJoCo's C engine "
                        "stepping the MJX backend's model in real time; default planar)")
    h.add_argument("--fault", default="none", choices=FAULTS, help="fault to inject")
    h.add_argument("--fault-at", type=float, default=3.0,
                   help="seconds into the scenario (default 3)")
    h.add_argument("--no-compare", action="store_true", help="skip the JAX reference run")
    h.add_argument("--out", required=True, help="output folder")
    h.set_defaults(func=_hil)


def _export(args) -> int:
    from jaxslide.export import export

    export(args.gains, args.out, estimator=args.estimator, tflite=args.tflite)
    return 0


def _add_export_parser(sub) -> None:
    ex = sub.add_parser(
        "export", help="write a tuned controller as one bundle file for the robot's runtime",
        description="Write the gains of a tuning run (RUN/gains.json, with RUN/config.json and "
                    "RUN/report.json for the controller settings and the provenance) and an "
                    "estimator as one versioned bundle (.npz with a JSON manifest and a SHA-256) "
                    "that 'jaxslide-runtime run --bundle FILE' loads and checks.")
    ex.add_argument("--gains", required=True, help="a tuning run's gains.json")
    what = ex.add_mutually_exclusive_group()
    what.add_argument("--estimator", metavar="ideal|raw|FILE.npz",
                      help="the estimator: ideal or raw (the sensor's own reading) or LSTM "
                           "weights (default: the tuning run's, if ideal or raw)")
    what.add_argument("--tflite", metavar="FILE",
                      help="the paper's published LSTM (.tflite), imported into the bundle")
    ex.add_argument("--out", required=True, help="the bundle file to write")
    ex.set_defaults(func=_export, out_is_file=True)


def _render(args) -> int:
    from jaxslide import render

    done = render.render(args.run, args.scenario, args.out, fps=args.fps, horizon=args.horizon,
                         renderer=args.renderer, crop=args.crop)
    frames = done.frames
    print(f"scenario {args.scenario} of {args.run}: {len(frames.period)} frames at {args.fps} "
          f"fps over {frames.time[-1]:.2f} s, contact in {int(frames.in_contact.any(1).sum())}, "
          f"drawn by {done.renderer}")
    print(f"wrote {done.out}")
    return 0


def _add_render_parser(sub) -> None:
    from jaxslide.render import CROP_REACH, CROPS, DEFAULT_CROP, DEFAULT_FPS, RENDERERS

    r = sub.add_parser(
        "render", help="animate one scenario of a simulate or tune run (MuJoCo or top view)",
        description="Re-simulate scenario K of RUN (the --out folder of jaxslide simulate, or "
                    "of jaxslide tune: its config with the tuned gains of gains.json) with its "
                    "trajectory recorded, and write an animation: MuJoCo's offscreen render of "
                    "the MJCF model where a GL backend works (EGL without a display), else a "
                    "top view in the world frame (the robot's hull and bumper arc, the path); "
                    "both with the pedestrians, the contact point and the force arrow, the "
                    "attractor, and t, v, ω, F_c, F_n, γ.")
    r.add_argument("run", metavar="RUN", help="output folder of jaxslide simulate or tune")
    r.add_argument("--scenario", type=int, required=True, metavar="K",
                   help="index of the scenario in the run's [scenarios], in [0, count)")
    r.add_argument("--out", required=True, help="the animation: FILE.gif, or FILE.mp4 "
                                                "(needs ffmpeg)")
    r.add_argument("--fps", type=int, default=DEFAULT_FPS,
                   help=f"frames per second (default {DEFAULT_FPS}); control periods are "
                        "sampled at this rate")
    r.add_argument("--horizon", type=float, metavar="S",
                   help="simulated time [s] (default: the run's)")
    r.add_argument("--renderer", default="auto", metavar="|".join(RENDERERS),
                   help="mujoco: MuJoCo's offscreen renderer (an error where no GL backend "
                        "works); topview: the matplotlib top view; auto (default): mujoco "
                        "where it works, else the top view, saying why")
    r.add_argument("--crop", default=DEFAULT_CROP, metavar="|".join(CROPS),
                   help=f"the top view's limits: full: everything at every frame (every "
                        f"pedestrian, the attractor); auto (default): the robot's path and "
                        f"the pedestrians while within {CROP_REACH:g} m of it. Auto by "
                        f"default because a crowd run's crossers and counter-flowing walkers "
                        f"start up to 7 m aside and 13 m ahead, which makes the full view "
                        f"some 15 m wide and the robot and its contact a few pixels; with one "
                        f"pedestrian near the path both views are nearly the same. (The "
                        f"MuJoCo camera follows the robot either way.)")
    r.set_defaults(func=_render, out_is_file=True)


class OutputError(ValueError):
    """An output path that cannot be written: reported before any work is done."""


def _check_folders(flag: str, path: str, folders) -> None:
    """Of ``folders`` (``path`` or its parents, nearest first): none that exists is a file,
    and the nearest existing one is writable; errors name ``flag`` and ``path``."""
    for folder in folders:
        if folder.exists():
            if not folder.is_dir():
                where = "is" if folder == Path(path) else f"lies under {folder}, which is"
                raise OutputError(f"{flag} {path}: {where} a file, not a folder")
            if not os.access(folder, os.W_OK | os.X_OK):
                raise OutputError(f"{flag} {path}: {folder} is not writable")
            return


def check_output_dir(path: str, flag: str = "--out") -> Path:
    """Check, before any work, that the output folder ``path`` can be created or written: no
    part of it is a file, and its nearest existing folder is writable. Nothing is created
    here (a run that fails on its config leaves no folder behind)."""
    out = Path(path)
    _check_folders(flag, path, (out, *out.parents))
    return out


def check_output_file(path: str, flag: str = "--out") -> Path:
    """Check, before any work, that the file ``path`` can be written: it is not a folder,
    and its folder passes :func:`check_output_dir`'s checks."""
    out = Path(path)
    if out.is_dir():
        raise OutputError(f"{flag} {path}: is a folder; give a file name")
    _check_folders(flag, path, out.parents)
    return out


def _check_outputs(args) -> None:
    """The command's outputs: ``--out`` (a file where its parser sets ``out_is_file``, else
    a folder) and ``--json``."""
    if getattr(args, "out", None) is not None:
        if getattr(args, "out_is_file", False):
            check_output_file(args.out)
        else:
            check_output_dir(args.out)
    if getattr(args, "json", None):
        check_output_file(args.json, "--json")


def version() -> str:
    try:
        return metadata.version("jaxslide")
    except metadata.PackageNotFoundError:
        return "unknown (not installed)"


def main(argv=None) -> int:
    """Run the command line ``argv`` (default: ``sys.argv[1:]``); returns the exit status.
    (The ``jaxslide`` program is :mod:`jaxslide.__main__`, which also handles Ctrl-C.)"""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "repetitions", 1) < 1:
        parser.error("--repetitions must be at least 1")
    from jaxslide.model.scenarios import ConfigError

    try:
        # Before any JAX operation: the CPU device count is fixed once JAX's backends start.
        startup.configure(args.cpu_devices, args.compile_cache)
        _check_outputs(args)
        interrupt.OUTPUT["out"] = getattr(args, "out", None)
        return args.func(args)
    except (ConfigError, ValueError, FileNotFoundError) as e:
        print(f"jaxslide: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
