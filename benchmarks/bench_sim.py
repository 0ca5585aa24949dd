"""Simulator throughput benchmark: batched forward and gradient vs a per-scenario Python loop.

Measures, for each batch size, the throughput of ``simulate`` (forward, metrics only) and of
``jax.value_and_grad`` of a tuning loss with respect to the sliding-DS gains, in
*scenario-control-steps per second* (batch × horizon steps / wall time), together with the
JIT compile time of each and the peak memory. In the same run it times the baseline a user
without batching would write: a jitted single-scenario rollout called once per scenario in a
Python loop.

    python benchmarks/bench_sim.py                       # batches 1, 64, 1024, 4096; 2 s
    python benchmarks/bench_sim.py --json results/bench_sim.json
    python benchmarks/bench_sim.py --quick               # smoke run: batches 1, 64; 0.5 s
    python benchmarks/bench_sim.py --devices 2           # each batch split over 2 devices

Timing: each function is compiled ahead of time (``lower().compile()``, timed as the compile
time), called once to warm up, then called ``--repeats`` times with
``jax.block_until_ready``; the median is reported. Peak memory is the device allocator's
``peak_bytes_in_use`` where the backend reports it (GPU), else the process's peak resident
set size (CPU); both are peaks of the whole process so far, so with batches in increasing
order each row is dominated by its own batch. The compiled executable's own temporary
buffer size (``memory_analysis``) is reported beside it where available.

Only numpy and jax are needed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path


def _requested_devices(argv) -> int:
    """``--devices N`` read before jax starts: the CPU device count must be set first."""
    for i, a in enumerate(argv):
        if a == "--devices" and i + 1 < len(argv):
            return int(argv[i + 1])
        if a.startswith("--devices="):
            return int(a.split("=", 1)[1])
    return 1


if _requested_devices(sys.argv) > 1 and "host_platform_device_count" not in os.environ.get(
        "XLA_FLAGS", ""):
    # Split the host CPU into N XLA devices (ignored by GPU backends).
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_"
                               f"device_count={_requested_devices(sys.argv)}").strip()

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxslide.control.sliding_ds import ControllerParams  # noqa: E402
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios  # noqa: E402
from jaxslide.sharding import batch_mesh, shard_scenarios  # noqa: E402
from jaxslide.simulate import SimConfig, SimParams, rollout, simulate  # noqa: E402

DEFAULT_BATCHES = (1, 64, 1024, 4096)
QUICK_BATCHES = (1, 64)


# ---------------------------------------------------------------------------------------
# Environment


def cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def device_info() -> dict:
    dev = jax.devices()[0]
    return {
        "platform": dev.platform,
        "device_kind": dev.device_kind,
        "device_count": jax.device_count(),
        "cpu_count": cpu_count(),
        "cpu_count_os": os.cpu_count(),
        "machine": platform.machine(),
    }


def versions() -> dict:
    import jaxlib

    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": getattr(jaxlib, "__version__", "unknown"),
        "numpy": np.__version__,
    }


def write_json(path, report: dict, indent: int = 2) -> Path:
    """Write a benchmark's report to ``path`` (parents created) and say so."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=indent) + "\n")
    print(f"wrote {path}", flush=True)
    return path


def device_memory_stats():
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - backends without allocator stats
        return None
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return stats


def memory_source() -> str:
    return "device_peak_bytes_in_use" if device_memory_stats() else "process_peak_rss"


def peak_memory_mb() -> float:
    stats = device_memory_stats()
    if stats:
        return stats["peak_bytes_in_use"] / 2**20
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # Linux reports kilobytes, macOS bytes.
    return rss / 2**20 if sys.platform == "darwin" else rss / 2**10


def temp_memory_mb(compiled):
    try:
        analysis = compiled.memory_analysis()
        return None if analysis is None else analysis.temp_size_in_bytes / 2**20
    except Exception:  # noqa: BLE001 - not every backend/version provides it
        return None


# ---------------------------------------------------------------------------------------
# Timing


def compile_timed(fn, *args):
    """AOT-compile ``fn`` for ``args``; returns (compiled, seconds)."""
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*args).compile()
    return compiled, time.perf_counter() - t0


def time_call(fn, *args, repeats: int, warmup: int = 1) -> float:
    """Median wall time [s] of ``fn(*args)`` after ``warmup`` calls."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


# ---------------------------------------------------------------------------------------
# Workloads


def tuning_loss(sliding, params: SimParams, scenarios, config: SimConfig):
    """Mean over scenarios of (mean_force - F_n)²/100 + peak_force/100 + transient_time."""
    p = params.replace(controller=params.controller.replace(sliding=sliding))
    m = simulate(p, scenarios, config).metrics
    per = ((m.mean_force - sliding.force_limit) ** 2 / 100.0 + m.peak_force / 100.0
           + m.transient_time)
    return jnp.mean(per)


def make_workloads(config: SimConfig, grad_config: SimConfig, forward_mode: str):
    fwd_params = SimParams(controller=ControllerParams(mode=forward_mode))
    grad_params = SimParams(controller=ControllerParams(mode="smooth"))

    def forward(params, scenarios):
        return simulate(params, scenarios, config).metrics

    value_and_grad = jax.value_and_grad(tuning_loss)

    def gradient(sliding, params, scenarios):
        return value_and_grad(sliding, params, scenarios, grad_config)

    def single(params, scenario):
        return rollout(params, scenario, config).metrics

    return fwd_params, grad_params, forward, gradient, single


def run(args) -> dict:
    config = SimConfig(horizon=args.horizon, substeps=args.substeps,
                       latency_steps=args.latency)
    grad_config = SimConfig(horizon=args.horizon, substeps=args.substeps,
                            latency_steps=args.latency, remat=args.remat)
    n_steps = config.steps(ControllerParams().time_step)
    batches = sorted(set(args.batches))
    scen_all = generate_scenarios(ScenarioConfig(count=max(max(batches), args.baseline_count),
                                                 seed=args.seed))
    fwd_params, grad_params, forward, gradient, single = make_workloads(
        config, grad_config, args.forward_mode)
    sliding = grad_params.controller.sliding

    results = []
    for b in batches:
        scen = jax.block_until_ready(shard_scenarios(scen_all.take(slice(0, b)), args.mesh))
        row = {"batch": b}
        compiled, row["compile_s"] = compile_timed(forward, fwd_params, scen)
        row["forward_temp_mb"] = temp_memory_mb(compiled)
        t = time_call(compiled, fwd_params, scen, repeats=args.repeats)
        row["forward_s"] = t
        row["forward_steps_per_s"] = b * n_steps / t
        del compiled
        if not args.no_grad:
            compiled, row["grad_compile_s"] = compile_timed(gradient, sliding, grad_params, scen)
            row["grad_temp_mb"] = temp_memory_mb(compiled)
            t = time_call(compiled, sliding, grad_params, scen, repeats=args.repeats)
            row["grad_s"] = t
            row["grad_steps_per_s"] = b * n_steps / t
            value, grads = compiled(sliding, grad_params, scen)
            row["grad_finite"] = bool(np.isfinite(float(value)) and all(
                np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads)))
            del compiled
        else:
            row.update(grad_compile_s=None, grad_temp_mb=None, grad_s=None,
                       grad_steps_per_s=None, grad_finite=None)
        row["peak_memory_mb"] = peak_memory_mb()
        results.append(row)
        _print_row(row)

    # Baseline: one jitted single-scenario rollout per scenario, in a Python loop.
    nb = args.baseline_count
    singles = [jax.block_until_ready(jax.tree_util.tree_map(lambda x, i=i: x[i], scen_all))
               for i in range(nb)]
    compiled, base_compile = compile_timed(single, fwd_params, singles[0])
    jax.block_until_ready(compiled(fwd_params, singles[0]))

    def loop():
        for s in singles:
            jax.block_until_ready(compiled(fwd_params, s))

    times = []
    for _ in range(max(1, args.baseline_repeats)):
        t0 = time.perf_counter()
        loop()
        times.append(time.perf_counter() - t0)
    base_t = statistics.median(times)
    baseline = nb * n_steps / base_t
    largest = results[-1]

    return {
        "benchmark": "jaxslide.simulate",
        "unit": "scenario-control-steps per second",
        "device": device_info(),
        "versions": versions(),
        "config": {
            "horizon": config.horizon,
            "control_steps": n_steps,
            "control_rate_hz": 1.0 / ControllerParams().time_step,
            "substeps": config.substeps,
            "latency": config.latency_steps,
            "estimator": config.estimator,
            "forward_mode": args.forward_mode,
            "grad_mode": "smooth",
            "grad_remat": grad_config.remat,
            "grad_wrt": "SimParams.controller.sliding",
            "loss": "mean((mean_force - F_n)^2/100 + peak_force/100 + transient_time)",
            "scenario_seed": args.seed,
            "repeats": args.repeats,
            "timing": "median wall time after 1 warm-up call, jax.block_until_ready",
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
        },
        "peak_memory_source": memory_source(),
        "results": results,
        "baseline": {
            "description": "jitted single-scenario rollout called per scenario in a Python loop",
            "scenarios": nb,
            "compile_s": base_compile,
            "seconds": base_t,
            "per_scenario_ms": 1e3 * base_t / nb,
        },
        "baseline_steps_per_s": baseline,
        "largest_batch": largest["batch"],
        "speedup_vs_baseline": largest["forward_steps_per_s"] / baseline,
    }


# ---------------------------------------------------------------------------------------
# Output


_HEADER = (f"{'batch':>6} {'fwd steps/s':>12} {'grad steps/s':>13} {'fwd compile':>12} "
           f"{'grad compile':>13} {'peak MB':>9}")


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def _print_row(row):
    print(f"{row['batch']:>6} {_fmt(row['forward_steps_per_s'], '12.3e')} "
          f"{_fmt(row['grad_steps_per_s'], '13.3e')} {_fmt(row['compile_s'], '11.2f')}s "
          f"{_fmt(row.get('grad_compile_s'), '12.2f')}s {_fmt(row['peak_memory_mb'], '9.0f')}",
          flush=True)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batches", type=lambda s: [int(x) for x in s.split(",") if x],
                    default=None, help="comma-separated batch sizes (default 1,64,1024,4096)")
    ap.add_argument("--horizon", type=float, default=None,
                    help="simulated time [s] (default 2.0 = 400 control steps)")
    ap.add_argument("--substeps", type=int, default=SimConfig.substeps)
    ap.add_argument("--latency", type=int, default=SimConfig.latency_steps,
                    help="command latency in control periods")
    ap.add_argument("--forward-mode", choices=("exact", "smooth"), default="exact",
                    help="controller mode of the forward benchmark (gradient: always smooth)")
    ap.add_argument("--remat", action=argparse.BooleanOptionalAction, default=True,
                    help="SimConfig(remat=...) for the gradient (default on)")
    ap.add_argument("--no-grad", action="store_true", help="skip the gradient benchmark")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed calls per point, median reported (default 5)")
    ap.add_argument("--baseline-count", type=int, default=None,
                    help="scenarios in the Python-loop baseline (default 64)")
    ap.add_argument("--baseline-repeats", type=int, default=1,
                    help="timed passes over the baseline's scenarios (median)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: batches 1,64, horizon 0.5 s, 2 repeats, 8 baseline scenarios")
    ap.add_argument("--json", type=Path, default=None, help="write the results to this file")
    ap.add_argument("--devices", type=int, default=1,
                    help="split each batch over this many devices (on the CPU: XLA host "
                         "devices, one per core; default 1)")
    args = ap.parse_args(argv)
    if not 1 <= args.devices <= len(jax.devices()):
        ap.error(f"--devices {args.devices}: this process has {len(jax.devices())} device(s)"
                 f" (on the CPU pass --devices on the command line so it is set before jax "
                 f"starts)")
    args.mesh = batch_mesh(jax.devices()[:args.devices])
    q = args.quick
    if args.batches is None:
        args.batches = list(QUICK_BATCHES if q else DEFAULT_BATCHES)
    if args.horizon is None:
        args.horizon = 0.5 if q else 2.0
    if args.repeats is None:
        args.repeats = 2 if q else 5
    if args.baseline_count is None:
        args.baseline_count = 8 if q else 64
    if not args.batches or min(args.batches) < 1:
        ap.error("--batches: give positive integers")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    dev = device_info()
    print(f"jaxslide simulate benchmark — {dev['platform']} ({dev['device_kind']}), "
          f"{dev['cpu_count']} CPU cores, jax {jax.__version__}")
    print(f"horizon {args.horizon} s, substeps {args.substeps}, latency {args.latency}, "
          f"forward mode {args.forward_mode}, gradient smooth (remat={args.remat}); "
          f"throughput in scenario-control-steps/s; peak memory: {memory_source()}")
    print(_HEADER, flush=True)
    with jax.set_mesh(args.mesh):
        report = run(args)
    report["config"]["mesh_devices"] = args.devices
    b = report["baseline"]
    print(f"baseline (Python loop over {b['scenarios']} jitted single-scenario rollouts): "
          f"{report['baseline_steps_per_s']:.3e} steps/s ({b['per_scenario_ms']:.2f} ms/scenario)")
    print(f"batched forward at batch {report['largest_batch']} vs baseline: "
          f"{report['speedup_vs_baseline']:.1f}x")
    if args.json is not None:
        write_json(args.json, report)
    return report


if __name__ == "__main__":
    main()
