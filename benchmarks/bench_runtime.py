"""Per-control-step latency of the robot runtime (``deploy/jaxslide_runtime``) on this CPU, next to
the LiteRT interpreter running the paper's published LSTM.

Rows (each timed call by call with ``time.perf_counter_ns``; median, p99, p99.9, max):

- ``litert``: the LiteRT interpreter (``ai_edge_litert``, 1 thread) on one 36-float window
  (``set_tensor``, ``invoke``, three ``get_tensor``), running ``qolo_bumper_lstm.tflite`` — the
  baseline (skipped, with a message, without the file or the package);
- ``lstm_forward``: the NumPy reference forward pass over one (6, 6) window (what the runtime
  ran each period before the streaming estimator);
- ``lstm_stream``: ``LSTMEstimator.update`` on one sample (the streaming estimator);
- ``controller_step``: the sliding-DS law alone (contact estimation, the law, Qolo's limits) on
  the stream's contact wrench;
- ``runtime_composed``: the runtime's work composed here: offset removal,
  ``LSTMEstimator.update``, ``controller_step`` (no input checks, no log fields);
- ``runtime_step``: the whole step: ``jaxslide_runtime.runtime.Runtime(bundle).step(raw,
  nominal, now)`` with an LSTM bundle of the published weights (calibrated on quiet samples),
  skipped with a message where that module is not importable; then the targets are judged on
  ``runtime_composed``, and the report says which row they were judged on
  (``targets.whole_step_row``) and which file the Runtime came from.

Input: a realistic 200 Hz stream (``contact_stream``): a raw 6-axis sample with a sensor offset
and noise, contacts that ramp up to 30–90 N at a drifting angle, hold and release, between
stretches of no contact, and a planner command that varies; so the law switches on and off and
its branches (release, speed bound, limits) are exercised — the report gives the fraction of
steps on which the law acted. The published weights (imported from the ``.tflite`` in a
subprocess, so this process never imports JAX, as on the robot) or, without them, random
weights of the same shapes (the same cost).

Timing: after a warm-up, each row runs ``--steps`` steps in ``--rounds`` interleaved rounds (so
a change in the shared machine's load shows in every row, not in one), the garbage collector
disabled during timing, one ``perf_counter_ns`` pair around each call (its own cost, the
``timer`` row, is not subtracted).

- ``hil_jitter``: the real-time HIL loop (``jaxslide hil --mode realtime``): each active
  cycle's start lateness after its deadline and the deviation of the cycle spacing from 5 ms,
  from the runtime's own log (skipped without jaxslide).

    python benchmarks/bench_runtime.py --json benchmarks/results/bench_runtime_cpu.json
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "deploy"))

from jaxslide_runtime import lstm, qolo  # noqa: E402
from jaxslide_runtime import sliding_ds as sds  # noqa: E402

REFERENCE = Path(os.environ.get("JAXSLIDE_REFERENCE", ROOT.parent / "shared" / "reference"))
TFLITE_NAME = "qolo_bumper_lstm.tflite"
#: Targets of issue 12: the whole step's median at or below LiteRT's, its p99.9 below 1 ms.
P999_TARGET_US = 1000.0
#: The paper's head widths (SPEC §8), for random weights of the published shapes.
HEAD_WIDTHS = {"fx": (22, 18, 24, 1), "fy": (26, 24, 1), "mz": (16, 16, 1)}
#: A fixed sensor offset [N, N, N, N·m, N·m, N·m] (what calibration removes) and noise σ.
SENSOR_OFFSET = np.array([3.1, -2.4, 12.0, 0.35, -0.2, 0.6])
SENSOR_NOISE = np.array([0.3, 0.3, 0.5, 0.02, 0.02, 0.03])


# ---------------------------------------------------------------------------------------------
# Inputs
# ---------------------------------------------------------------------------------------------


def contact_stream(n: int, seed: int = 0, period: float = qolo.CONTROL_PERIOD):
    """A 200 Hz log of n steps: raw samples (n, 6) in S with offset and noise, the contact
    wrench (n, 3) (F_xS, F_yS, M_zS) without offset, and planner commands (n, 2) (v_u, ω_u).

    Cycles of 2 s: 0.5 s without contact, 0.5 s ramping the normal force up to 30–90 N at an
    angle γ in ±1 rad (with friction up to ±30 % of it), 0.5 s holding it while γ drifts, 0.5 s
    releasing it (SPEC §2 sensor wrench of the force at c(γ)).
    """
    rng = np.random.default_rng(seed)
    cycle = 400
    cycles = n // cycle + 1
    k = np.arange(cycles * cycle) % cycle
    peak = rng.uniform(30.0, 90.0, cycles).repeat(cycle)
    gamma0 = rng.uniform(-1.0, 1.0, cycles).repeat(cycle)
    friction = rng.uniform(-0.3, 0.3, cycles).repeat(cycle)
    q = cycle // 4
    envelope = np.select([k < q, k < 2 * q, k < 3 * q], [0.0, (k - q) / q, 1.0],
                         (cycle - k) / q)
    f_n = peak * envelope
    f_t = friction * f_n
    gamma = gamma0 + 0.2 * np.sin(2 * np.pi * k / cycle)
    s, c = np.sin(gamma), np.cos(gamma)
    r = qolo.BUMPER_RADIUS
    wrench = np.stack([f_n * s - f_t * c, f_n * c + f_t * s, -r * f_t], -1)[:n]
    raw = np.zeros((n, 6))
    raw[:, [0, 1, 5]] = wrench
    raw += SENSOR_OFFSET + SENSOR_NOISE * rng.standard_normal((n, 6))
    t = np.arange(n) * period
    nominal = np.stack([0.8 + 0.2 * np.sin(2 * np.pi * t / 7.0),
                        0.3 * np.sin(2 * np.pi * t / 5.0)], -1)
    return raw, wrench + SENSOR_NOISE[[0, 1, 5]] * rng.standard_normal((n, 3)), nominal


def quiet_samples(n: int = 200, seed: int = 1) -> np.ndarray:
    """(n, 6) raw samples of an untouched bumper (offset and noise): the calibration input."""
    rng = np.random.default_rng(seed)
    return SENSOR_OFFSET + SENSOR_NOISE * rng.standard_normal((n, 6))


def published_or_random_weights() -> tuple[dict[str, np.ndarray], str]:
    """The published LSTM's arrays (imported in a subprocess with jaxslide) or random ones."""
    tflite = REFERENCE / TFLITE_NAME
    if tflite.is_file():
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "lstm.npz"
            code = ("import sys; from jaxslide.estimation.tflite_import import "
                    "import_tflite_to_file; import_tflite_to_file(sys.argv[1], sys.argv[2])")
            env = dict(os.environ, JAX_PLATFORMS="cpu",
                       PYTHONPATH=os.pathsep.join([str(ROOT), str(ROOT / "deploy"),
                                                   os.environ.get("PYTHONPATH", "")]))
            result = subprocess.run([sys.executable, "-c", code, str(tflite), str(out)],
                                    env=env, capture_output=True, text=True)
            if result.returncode == 0:
                return lstm.load_lstm_arrays(out), f"imported {TFLITE_NAME}"
            reason = result.stderr.strip().splitlines()[-1:] or ["?"]
            print(f"could not import {tflite}: {reason[0]}; random weights", file=sys.stderr)
    rng = np.random.default_rng(0)
    # Output scales of contact size (tens of N): the law acts on the estimate (its costlier
    # branch); the report gives how often.
    a = {"input_scale": np.full(6, 50.0), "output_scale": np.array([25.0, 25.0, 5.0]),
         "lstm/kernel": rng.normal(0, 0.3, (6, 48)),
         "lstm/recurrent_kernel": rng.normal(0, 0.3, (12, 48)), "lstm/bias": np.zeros(48)}
    for head, widths in HEAD_WIDTHS.items():
        n = lstm.UNITS
        for k, w in enumerate(widths):
            a[f"{head}/dense_{k}/kernel"] = rng.normal(0, 0.3, (n, w))
            a[f"{head}/dense_{k}/bias"] = np.zeros(w)
            n = w
    return a, "random, published shapes (published model absent)"


# ---------------------------------------------------------------------------------------------
# Rows: each a callable step(k) over the stream, state kept between calls
# ---------------------------------------------------------------------------------------------


def litert_row(raw):
    """step(k): LiteRT on the zero-padded window ending at sample k (or a reason it is absent)."""
    path = REFERENCE / TFLITE_NAME
    if not path.is_file():
        return None, f"skipped: {path} not found (set JAXSLIDE_REFERENCE)"
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError:
        return None, "skipped: ai_edge_litert is not installed"
    interp = Interpreter(model_path=str(path), num_threads=1)
    interp.allocate_tensors()
    inp = interp.get_input_details()[0]["index"]
    outs = [o["index"] for o in interp.get_output_details()]
    windows = padded_windows(raw).astype(np.float32).reshape(len(raw), 1, 36)
    set_tensor, invoke, get_tensor = interp.set_tensor, interp.invoke, interp.get_tensor
    o0, o1, o2 = outs

    def step(k):
        set_tensor(inp, windows[k])
        invoke()
        return get_tensor(o0), get_tensor(o1), get_tensor(o2)
    return step, "published model, LiteRT interpreter, 1 thread, one (1, 36) float32 window"


def padded_windows(raw) -> np.ndarray:
    """(n, 6, 6) the window at every step (zeros before the first sample), offset removed."""
    x = raw - SENSOR_OFFSET
    padded = np.concatenate([np.zeros((lstm.WINDOW - 1, 6)), x])
    return np.stack([padded[k:k + lstm.WINDOW] for k in range(len(x))])


def runtime_row(arrays, raw, nominal, period):
    """step(k) of ``runtime.Runtime(bundle).step`` with an LSTM bundle, or (None, reason)."""
    try:
        from jaxslide_runtime import runtime as runtime_module
        from jaxslide_runtime.bundle import paper_bundle
    except ImportError as error:
        return None, f"skipped: jaxslide_runtime.runtime is not importable ({error})"
    bundle = dataclasses.replace(paper_bundle(), estimator="lstm", lstm=arrays)
    runtime = runtime_module.Runtime(bundle)
    calibration = runtime.calibrate(quiet_samples())
    if not calibration.ok:
        return None, f"skipped: Runtime.calibrate refused the quiet samples ({calibration.reason})"
    runtime.reset((0.0, 0.0))
    step_fn = runtime.step

    def step(k):
        return step_fn(raw[k], nominal[k], k * period)
    return step, (f"jaxslide_runtime.runtime.Runtime(bundle).step from "
                  f"{Path(runtime_module.__file__).resolve()}")


def composed_row(arrays, params, raw, nominal):
    """step(k) of the runtime's work composed here: offset removal, the LSTM, the law."""
    offset = quiet_samples().mean(0)
    estimator = lstm.LSTMEstimator(arrays)
    controller = sds.controller_step
    state = [sds.init_controller_state((0.0, 0.0))]

    def step(k):
        estimate = estimator.update(raw[k] - offset)
        state[0], command = controller(params, state[0], estimate, nominal[k])
        return command, state[0].active
    return step, "offset removal + LSTMEstimator.update + controller_step, composed here"


def rows(raw, wrench, nominal, arrays, params, period):
    """name → (step(k), note); a None step is skipped (the note says why)."""
    out = {}
    step, note = litert_row(raw)
    out["litert"] = (step, note)
    windows = padded_windows(raw)
    forward = lstm.lstm_forward
    out["lstm_forward"] = (lambda k: forward(arrays, windows[k]),
                           "NumPy reference forward pass over one (6, 6) window")
    estimator = lstm.LSTMEstimator(arrays)
    samples = raw - SENSOR_OFFSET
    update = estimator.update
    out["lstm_stream"] = (lambda k: update(samples[k]),
                          "LSTMEstimator.update (StreamingLSTM) on one sample")
    state = [sds.init_controller_state((0.0, 0.0))]
    controller = sds.controller_step

    def control(k):
        state[0], command = controller(params, state[0], wrench[k], nominal[k])
        return command, state[0].active
    out["controller_step"] = (control, "controller_step on the stream's contact wrench")
    out["runtime_composed"] = composed_row(arrays, params, raw, nominal)
    out["runtime_step"] = runtime_row(arrays, raw, nominal, period)
    out["timer"] = (lambda k: None, "an empty call: the cost of the timing itself")
    return out


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------


def time_rows(table: dict, steps: int, warmup: int, rounds: int) -> dict[str, np.ndarray]:
    """Per-call wall times [ns] of each row over the same stream, rounds interleaved."""
    clock = time.perf_counter_ns
    live = {name: entry[0] for name, entry in table.items() if entry[0] is not None}
    times = {name: np.zeros(steps, np.int64) for name in live}
    for step in live.values():
        for k in range(warmup):
            step(k)
    bounds = np.linspace(0, steps, rounds + 1).astype(int)
    gc.collect()
    gc.disable()
    try:
        for r in range(rounds):
            for name, step in live.items():
                out = times[name]
                for k in range(bounds[r], bounds[r + 1]):
                    t0 = clock()
                    step(warmup + k)
                    out[k] = clock() - t0
    finally:
        gc.enable()
    return times


def summary(ns: np.ndarray) -> dict:
    us = ns / 1e3
    p50, p99, p999 = np.percentile(us, [50, 99, 99.9])
    return {"median_us": float(p50), "p99_us": float(p99), "p99_9_us": float(p999),
            "max_us": float(us.max()), "mean_us": float(us.mean()), "count": int(us.size)}


def active_fraction(step, n: int, offset: int) -> float | None:
    """The fraction of steps on which the law acted (the row re-run untimed from its state)."""
    hits = 0
    for k in range(n):
        out = step(offset + k)
        active = getattr(out, "active", None)
        if active is None and isinstance(out, tuple) and len(out) == 2:
            active = out[1]
        if active is None:
            return None
        hits += bool(active)
    return hits / n


def machine() -> dict:
    model = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        from importlib.metadata import version
        litert_version = version("ai-edge-litert")
    except Exception:  # noqa: BLE001 - absent or unreadable metadata
        litert_version = None
    return {"platform": platform.platform(), "machine": platform.machine(),
            "cpu_model": model or platform.processor(), "cpu_count": os.cpu_count(),
            "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
            else None,
            "python": platform.python_version(), "python_implementation":
            platform.python_implementation(), "numpy": np.__version__,
            "ai_edge_litert": litert_version}


def run(args) -> dict:
    period = qolo.CONTROL_PERIOD
    total = args.warmup + args.steps + args.coverage_steps
    raw, wrench, nominal = contact_stream(total, seed=args.seed)
    arrays, source = published_or_random_weights()
    params = sds.ControllerParams()
    table = rows(raw, wrench, nominal, arrays, params, period)
    load_before = os.getloadavg()
    started = time.perf_counter()
    times = time_rows(table, args.steps, args.warmup, args.rounds)
    elapsed = time.perf_counter() - started
    load_after = os.getloadavg()

    results = []
    baseline = summary(times["litert"]) if "litert" in times else None
    for name, (step, note) in table.items():
        row = {"name": name, "note": note}
        if step is None:
            row["skipped"] = True
        else:
            row.update(summary(times[name]))
            if baseline is not None:
                row["median_vs_litert"] = row["median_us"] / baseline["median_us"]
            if name in ("controller_step", "runtime_composed", "runtime_step"):
                row["law_active_fraction"] = active_fraction(
                    step, args.coverage_steps, args.warmup + args.steps)
        results.append(row)
    # The whole step: the Runtime where it runs, else the same work composed here.
    whole_name = "runtime_step" if table["runtime_step"][0] is not None else "runtime_composed"
    whole = next(r for r in results if r["name"] == whole_name)
    targets = {"whole_step_row": whole_name, "p99_9_below_us": P999_TARGET_US,
               "p99_9_met": whole["p99_9_us"] < P999_TARGET_US}
    if baseline is not None:
        targets.update(median_at_or_below_litert=whole["median_us"] <= baseline["median_us"],
                       litert_median_us=baseline["median_us"])
    return {
        "benchmark": "jaxslide_runtime per control step",
        "unit": "microseconds per call (one call = one 200 Hz control step's work)",
        "machine": machine(),
        "runtime_measured": table[whole_name][1],
        "config": {"weights": source, "steps": args.steps, "warmup_steps": args.warmup,
                   "rounds": args.rounds, "coverage_steps": args.coverage_steps,
                   "seed": args.seed, "controller": "paper gains (ControllerParams())",
                   "gc_disabled_during_timing": True,
                   "timer": "time.perf_counter_ns around each call, not subtracted "
                            "(see the timer row)",
                   "input": "contact_stream: offset + noise, 2 s cycles of no contact, "
                            "ramp to 30-90 N, hold, release; varying planner command"},
        "load_average_before": list(load_before), "load_average_after": list(load_after),
        "timing_seconds": elapsed,
        "results": results,
        "targets": targets,
    }


def hil_jitter(seconds: float) -> dict:
    """The HIL loop's period jitter: ``jaxslide hil --mode realtime`` (the runtime process on its
    monotonic clock at 200 Hz, the plant beside it), then, over the runtime's active cycles in
    its log, each cycle's start lateness after its deadline and the spacing of consecutive
    cycle starts. Needs jaxslide (JAX) for the plant: skipped with a message without it."""
    import subprocess
    import tempfile

    try:
        import jaxslide  # noqa: F401
    except ImportError:
        return {"skipped": True, "note": "jaxslide is not installed (the HIL plant needs it)"}
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy"))
    from jaxslide_runtime.log import read_log

    with tempfile.TemporaryDirectory() as out:
        done = subprocess.run([sys.executable, "-m", "jaxslide", "hil", "--bundle", "paper",
                               "--mode", "realtime", "--horizon", str(seconds), "--no-compare",
                               "--out", out], capture_output=True, text=True)
        if done.returncode:
            return {"skipped": True, "note": f"jaxslide hil failed: {done.stderr[-500:]}"}
        log = read_log(Path(out) / "runtime.jsonl")
    cycles = [c for c in log.cycles if c.get("state") == "ACTIVE"]
    late = np.array([c["late"] for c in cycles]) * 1e6
    starts = np.array([c["t"] for c in cycles])  # "t": the cycle's start on the loop clock
    spacing = np.diff(starts) * 1e6
    period = log.header["period"] * 1e6

    def stats(x):
        return {"median_us": float(np.median(x)), "p99_us": float(np.percentile(x, 99)),
                "p99_9_us": float(np.percentile(x, 99.9)), "max_us": float(x.max())}

    return {"cycles": len(cycles), "period_us": period, "start_lateness": stats(late),
            "period_deviation": stats(np.abs(spacing - period)),
            "overruns": int(cycles[-1]["overruns"]) if cycles else 0}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", help="write the report here")
    parser.add_argument("--steps", type=int, default=50000, help="timed steps per row")
    parser.add_argument("--warmup", type=int, default=2000, help="untimed steps per row first")
    parser.add_argument("--rounds", type=int, default=4, help="interleaved rounds")
    parser.add_argument("--coverage-steps", type=int, default=2000,
                        help="untimed steps after the timed ones, counting law activations")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--hil-seconds", type=float, default=8.0,
                        help="length of the real-time HIL run for the jitter row (0: skip)")
    args = parser.parse_args(argv)
    report = run(args)
    if args.hil_seconds > 0:
        report["hil_jitter"] = hil_jitter(args.hil_seconds)
    m = report["machine"]
    print(f"{m['cpu_model']}, {m['cpu_count']} cores; Python {m['python']}, NumPy {m['numpy']}"
          f"; weights: {report['config']['weights']}")
    print(f"whole step: {report['runtime_measured']}")
    print(f"{'row':<16} {'median':>9} {'p99':>9} {'p99.9':>9} {'max':>9}  {'vs LiteRT':>9}  [us]")
    for r in report["results"]:
        if r.get("skipped"):
            print(f"{r['name']:<16} {r['note']}")
            continue
        ratio = r.get("median_vs_litert")
        print(f"{r['name']:<16} {r['median_us']:>9.2f} {r['p99_us']:>9.2f} {r['p99_9_us']:>9.2f} "
              f"{r['max_us']:>9.1f}  {'-' if ratio is None else f'{ratio:.3f}x':>9}"
              + (f"  law active {r['law_active_fraction']:.0%}"
                 if r.get("law_active_fraction") is not None else ""))
    print(f"targets: {report['targets']}  (load {report['load_average_before'][0]:.2f} -> "
          f"{report['load_average_after'][0]:.2f}, {report['timing_seconds']:.1f} s timing)")
    j = report.get("hil_jitter")
    if j and not j.get("skipped"):
        print(f"HIL real-time loop, {j['cycles']} active cycles: start lateness median "
              f"{j['start_lateness']['median_us']:.0f} us, p99.9 {j['start_lateness']['p99_9_us']:.0f}"
              f" us, max {j['start_lateness']['max_us']:.0f} us; overruns {j['overruns']}")
    elif j:
        print(f"HIL jitter: {j['note']}")
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
