"""Estimator latency benchmark: the LSTM (and SVR) in JAX, batched and per single sample,
next to the LiteRT interpreter running the paper's published model on the same machine.

Rows (all on the same published weights where ``../shared/reference`` is present, imported
from ``qolo_bumper_lstm.tflite``; otherwise freshly initialised weights and no LiteRT row):

- ``lstm_jax_batched``: ``jit(lstm.predict)`` on a batch of windows, per batch size:
  samples/s and µs per sample (what a batched study or offline log analysis pays);
- ``lstm_jax_single``: one jitted call on one window (what one 200 Hz control period pays
  with JAX, dispatch included);
- ``lstm_numpy_runtime``: the robot runtime's NumPy forward (``deploy/jaxslide_runtime``)
  on one window;
- ``lstm_litert``: the LiteRT interpreter (``set_tensor``, ``invoke``, three
  ``get_tensor``) on one window: the baseline; every row reports its ratio to it (where
  LiteRT or the published model is absent, the NumPy runtime row is the baseline);
- ``svr_jax_batched`` / ``svr_jax_single``: the published three ν-SVRs (45,303 support
  vectors in all);
- ``loop_*``: the closed-loop simulator (forward) with ``ideal`` and with ``lstm``
  estimation, scenario-control-steps/s: the estimator's cost inside a tuning run.
  ``loop_lstm`` is the ``lstm`` stage as simulate runs it (``lstm.lstm_step_fused``); with
  ``--loop-flax``, also ``loop_lstm_flax``: the same program with the stage running the Flax
  model (``estimators.LSTM_FLAX``, what the stage ran before the fused form). The loop rows
  are timed in turns (one call of each per round), so that a shared machine's load falls on
  all of them alike.

    python benchmarks/bench_estimator.py --json benchmarks/results/bench_estimator_cpu.json
    python benchmarks/bench_estimator.py --quick --json /tmp/b.json   # smoke run
    python benchmarks/bench_estimator.py --loop-only --loop-flax  # loop rows, both forms

Timing: median wall time over ``--repeats`` calls after a warm-up call (the loop rows:
``--loop-repeats`` rounds), with ``jax.block_until_ready``.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "deploy"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_sim import device_info, versions, write_json  # noqa: E402
from jaxslide.estimation import lstm  # noqa: E402

DEFAULT_BATCHES = (1, 64, 1024, 16384)
QUICK_BATCHES = (1, 64)
REFERENCE = Path(os.environ.get("JAXSLIDE_REFERENCE", ROOT.parent / "shared" / "reference"))


def _median_seconds(fn, repeats):
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _windows(n, seed=0):
    rng = np.random.default_rng(seed)
    scale = np.array([100, 100, 10, 10, 10, 20.0], np.float32)
    return (rng.normal(size=(n, lstm.WINDOW, lstm.CHANNELS)) * scale).astype(np.float32)


def _row(name, batch, seconds, note=""):
    return {"name": name, "batch": batch, "seconds_per_call": seconds,
            "us_per_sample": 1e6 * seconds / batch, "samples_per_s": batch / seconds,
            "note": note}


def run(args) -> dict:
    weights, source = None, "random init (../shared/reference absent)"
    tflite_path = REFERENCE / "qolo_bumper_lstm.tflite"
    if tflite_path.is_file():
        from jaxslide.estimation.tflite_import import import_tflite
        weights, source = import_tflite(tflite_path), f"imported {tflite_path.name}"
    if weights is None:
        weights = lstm.init_weights(jax.random.key(0))
    batches = QUICK_BATCHES if args.quick else tuple(args.batches)
    repeats = args.repeats
    rows, loop = [], []
    svr_source, litert, numpy_row = None, None, None
    if not args.loop_only:
        svr_source, litert, numpy_row = _estimator_rows(args, weights, tflite_path, batches,
                                                        rows)
    if not args.no_loop:
        loop = _loop_rows(args, weights)

    # The baseline: LiteRT on the published model; where it cannot run (no reference folder
    # or no ai-edge-litert, e.g. on the GPU machines), the robot runtime's NumPy forward.
    baseline = litert if litert is not None else numpy_row
    for r in rows:
        r["speedup_vs_baseline_per_sample"] = baseline["us_per_sample"] / r["us_per_sample"]
    return {
        "benchmark": "jaxslide.estimation",
        "unit": "microseconds per sample (one sample = one 6 x 6 window)",
        "device": device_info(),
        "versions": {**versions(), **_more_versions()},
        "config": {"weights": source, "svr": svr_source, "repeats": repeats,
                   "loop_repeats": args.loop_repeats, "batches": list(batches),
                   "timing": "median wall time after 1 warm-up call, jax.block_until_ready; "
                             "loop rows timed in turns"},
        "results": rows,
        "loop": loop,
        "baseline": None if baseline is None else
        {"name": baseline["name"], "us_per_sample": baseline["us_per_sample"]},
        "paper_on_board_ms": {"lstm": 0.383, "svr": 10.63},
    }


def _estimator_rows(args, weights, tflite_path, batches, rows):
    """The estimator-alone rows (appended to rows): (svr source, LiteRT row, NumPy row)."""
    repeats = args.repeats

    predict = jax.jit(lstm.predict)
    for batch in batches:
        x = jnp.asarray(_windows(batch))
        t = _median_seconds(lambda: predict(weights, x).block_until_ready(), repeats)
        rows.append(_row("lstm_jax_batched", batch, t))
    x1 = jnp.asarray(_windows(1))
    rows.append(_row("lstm_jax_single", 1, _median_seconds(
        lambda: predict(weights, x1).block_until_ready(), repeats), "one jitted call"))

    from jaxslide_runtime.lstm import lstm_forward
    arrays = {k: np.asarray(v, np.float64) for k, v in lstm.to_arrays(weights).items()}
    w1 = np.asarray(x1[0], np.float64)
    numpy_row = _row("lstm_numpy_runtime", 1, _median_seconds(
        lambda: lstm_forward(arrays, w1), repeats), "deploy/jaxslide_runtime, float64")
    rows.append(numpy_row)

    litert = None
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError:
        Interpreter = None
    if Interpreter is not None and tflite_path.is_file():
        interp = Interpreter(model_path=str(tflite_path), num_threads=1)
        interp.allocate_tensors()
        inp = interp.get_input_details()[0]["index"]
        outs = [o["index"] for o in interp.get_output_details()]
        flat = np.asarray(x1).reshape(1, 36)

        def call():
            interp.set_tensor(inp, flat)
            interp.invoke()
            return [interp.get_tensor(o) for o in outs]

        litert = _row("lstm_litert", 1, _median_seconds(call, repeats),
                      "published model, LiteRT interpreter, 1 thread")
        rows.append(litert)

    from jaxslide.estimation import svr
    svr_prefix = REFERENCE / "qolo_bumper_svr"
    if (REFERENCE / "qolo_bumper_svr_Fx.npz").is_file():
        model, svr_source = svr.load_svr(svr_prefix), "published"
    else:  # random models of the published sizes: the cost is the same
        model, svr_source = _random_svr(svr), "random, published sizes"
    svr_fn = jax.jit(svr.predict)
    for batch in batches[:3]:
        raw = jnp.asarray(_windows(batch)[:, -1])
        rows.append(_row("svr_jax_batched", batch, _median_seconds(
            lambda: svr_fn(model, raw).block_until_ready(), repeats)))
    raw1 = jnp.asarray(_windows(1)[:, -1])
    rows.append(_row("svr_jax_single", 1, _median_seconds(
        lambda: svr_fn(model, raw1).block_until_ready(), repeats), f"{svr_source} ν-SVRs"))

    return svr_source, litert, numpy_row


def _flax_lstm_simulate(params, scenarios, config):
    """simulate's program with the ``lstm`` stage running the Flax model
    (``estimators.LSTM_FLAX``), compiled: a fresh jit traced while the registry holds that
    form (simulate's own jit cache holds the fused form for the same config)."""
    from jaxslide import simulate as simulation
    from jaxslide.estimation import estimators
    saved = estimators.ESTIMATORS["lstm"]
    estimators.ESTIMATORS["lstm"] = estimators.LSTM_FLAX
    try:
        return jax.jit(lambda p, s: simulation._simulate.__wrapped__(p, s, config)).lower(
            params, scenarios).compile()
    finally:
        estimators.ESTIMATORS["lstm"] = saved


def _loop_rows(args, weights):
    """Closed-loop rows: ideal, lstm (fused) and, with --loop-flax, lstm_flax, timed in
    turns."""
    from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
    from jaxslide.simulate import SimConfig, SimParams, simulate
    n = 64 if args.quick else args.loop_batch
    horizon = 0.5 if args.quick else args.loop_horizon
    scenarios = generate_scenarios(ScenarioConfig(count=n, seed=0))
    runs = {}
    stages = (("ideal", None), ("lstm", weights)) + (
        (("lstm_flax", weights),) if args.loop_flax else ())
    for name, est in stages:
        config = SimConfig(horizon=horizon, estimator="lstm" if est is not None else name)
        params = SimParams(estimator=est)
        if name == "lstm_flax":
            compiled = _flax_lstm_simulate(params, scenarios, config)
            call = functools.partial(compiled, params, scenarios)
        else:
            call = functools.partial(simulate, params, scenarios, config)
        runs[name] = (config, params, call)
    times = {name: [] for name in runs}
    for name, (_, _, call) in runs.items():  # warm-up (compilation)
        jax.block_until_ready(call().metrics.peak_force)
    for _ in range(args.loop_repeats):
        for name, (_, _, call) in runs.items():
            t0 = time.perf_counter()
            jax.block_until_ready(call().metrics.peak_force)
            times[name].append(time.perf_counter() - t0)
    loop = []
    for name, (config, params, _) in runs.items():
        t = statistics.median(times[name])
        steps = n * config.steps(params.controller.time_step)
        loop.append({"name": f"loop_{name}", "batch": n, "horizon_s": horizon,
                     "steps_per_s": steps / t, "seconds": t, "seconds_all": times[name]})
    ideal = loop[0]["steps_per_s"]
    for r in loop:
        r["slowdown_vs_ideal"] = ideal / r["steps_per_s"]
    return loop


#: Support vectors of the published models (F_x, F_y, M_z).
PUBLISHED_SUPPORT_VECTORS = (13886, 1441, 29976)


def _random_svr(svr):
    rng = np.random.default_rng(0)
    models = {}
    for name, n in zip(svr.OUTPUTS, PUBLISHED_SUPPORT_VECTORS):
        models[name] = svr.SVRModel(
            mu=rng.normal(size=5), sigma=rng.uniform(1, 10, 5), sv=rng.normal(size=(n, 5)),
            alpha=rng.normal(size=n), bias=np.float64(rng.normal()),
            kernel_scale=np.float64(svr.KERNEL_SCALE))
    return svr.SVREstimator(**models)


def _more_versions():
    out = {}
    for name in ("flax", "ai_edge_litert"):
        try:
            module = __import__(name)
            out[name] = getattr(module, "__version__", "unknown")
        except ImportError:
            out[name] = None
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write the report here")
    parser.add_argument("--quick", action="store_true", help="smoke run: small batches")
    parser.add_argument("--batches", type=int, nargs="+", default=list(DEFAULT_BATCHES))
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--loop-batch", type=int, default=1024)
    parser.add_argument("--loop-horizon", type=float, default=2.0,
                        help="simulated time of the closed-loop rows [s]")
    parser.add_argument("--loop-repeats", type=int, default=10,
                        help="timed rounds of the closed-loop rows")
    parser.add_argument("--no-loop", action="store_true", help="skip the closed-loop rows")
    parser.add_argument("--loop-flax", action="store_true",
                        help="also the closed loop with the lstm stage running the Flax model")
    parser.add_argument("--loop-only", action="store_true",
                        help="only the closed-loop rows (no estimator-alone rows)")
    args = parser.parse_args(argv)
    for flag, value, low in (("--repeats", args.repeats, 1), ("--loop-batch", args.loop_batch, 1),
                             ("--loop-repeats", args.loop_repeats, 1)):
        if value < low:
            parser.error(f"{flag} {value}: must be an integer >= {low}")
    if not args.loop_horizon > 0:
        parser.error(f"--loop-horizon {args.loop_horizon}: must be > 0 [s]")
    if any(b < 1 for b in args.batches):
        parser.error(f"--batches {args.batches}: every batch size must be >= 1")
    if args.no_loop and (args.loop_only or args.loop_flax):
        parser.error("--no-loop with --loop-only or --loop-flax: the loop rows are either "
                     "skipped or run")
    if args.quick:
        args.repeats = min(args.repeats, 20)
        args.loop_repeats = min(args.loop_repeats, 3)
    report = run(args)
    print(f"device: {report['device']}  weights: {report['config']['weights']}")
    if report["baseline"] is not None:
        print(f"baseline: {report['baseline']['name']}")
    print(f"{'name':<20} {'batch':>6} {'us/sample':>11} {'samples/s':>12} {'vs base':>10}")
    for r in report["results"]:
        ratio = r.get("speedup_vs_baseline_per_sample")
        print(f"{r['name']:<20} {r['batch']:>6} {r['us_per_sample']:>11.3f} "
              f"{r['samples_per_s']:>12.4g} {'-' if ratio is None else f'{ratio:.3g}x':>10}")
    for r in report["loop"]:
        print(f"{r['name']:<20} {r['batch']:>6} {r['steps_per_s']:>11.4g} steps/s (closed loop, "
              f"{r['slowdown_vs_ideal']:.2f}x the time of ideal)")
    if args.json:
        write_json(args.json, report)


if __name__ == "__main__":
    main()
