"""Sizing a run: memory per scenario of each workload, one tuning step over a large batch, and
the same step split over the devices of one host.

What a user needs to size a run of ``jaxslide tune`` (``--config``, default
``configs/tune_gpu.toml``, read by the project's config reader; its horizon, sub-steps,
latency, gains and objective):

1. Memory per scenario, from the compiled executables' ``memory_analysis()`` (argument +
   output + temporary bytes: what the call needs on the device besides the parameters) at
   ``--memory-batches`` batch sizes (compiled, never run), fitted as a + b·N (least
   squares; a [B] and b [B/scenario] reported with the fit's largest relative residual),
   for three workloads at the config's horizon and sub-steps:

   - ``forward``: ``simulate`` in the controller's ``exact`` mode, metrics only (what the
     held-out evaluation and ``jaxslide simulate`` run);
   - ``reverse_remat``: the reverse-mode ``value_and_grad`` of the training objective with
     each control period rematerialised (``jaxslide tune`` with ``scenario_clip = 1``;
     memory ∝ horizon × carry);
   - ``forward_mode_clipped``: the tuner's forward-mode clipped gradient
     (:func:`jaxslide.tune.gradient.clipped_gradient`, ``scenario_clip`` < 1; one tangent
     per tuned gain, memory independent of the horizon but for the sensor noise).

   And the scenarios themselves: the bytes per scenario of the ``Scenarios`` pytree.

2. One tuning step over ``--count`` scenarios (default 1,048,576 on a GPU, 4096 on the CPU):
   exactly what one Adam step of ``jaxslide tune`` computes — the jitted gradient the tuner
   builds (:func:`jaxslide.tune.gradient.training_gradient`: the clipped forward-mode
   gradient for ``tune_gpu.toml``), AOT-compiled, then the Adam update of
   :func:`jaxslide.tune.optimizers.adam` (global-norm clip, Adam, the z clip) — on a fresh
   minibatch of the config's distribution (:func:`jaxslide.tune.streams.scenario_stream`,
   step 0): compile time, the step's wall time (median of ``--repeats`` after one warm-up
   call of the gradient, whose objective and gradient are reported; one timed step after a
   warm-up longer than ``--long-call`` s), peak memory (the device allocator's
   ``peak_bytes_in_use`` where the backend reports it, GPU, per device; else the process's
   peak resident set; both are peaks of the process so far, so the D-device step's include
   the one-device step's on the first device) and scenario-control-steps/s. Before compiling, the memory fit
   predicts the step's bytes; if they exceed the device's limit (the allocator's
   ``bytes_limit``; on the CPU the host's physical memory) the step is not run and the
   report says so, with the devices that would be needed (N is never changed silently).
   The compiled step's own ``memory_analysis`` (``compiled_bytes``: per device, the
   program each device runs) is reported beside the prediction (``predicted_bytes``: all
   devices together, a·D + b·N).

3. With ``--devices D`` > 1: the same step on the same scenarios split over D devices
   through the sharding path of :mod:`jaxslide.sharding` (``jax.set_mesh`` of a D-device
   ``batch_mesh``, ``shard_scenarios``), beside the one-device step of the same run: the
   objective's and the gradient's largest relative differences (float rounding: each device
   simulates N / D scenarios with the one-device code) and the time ratio. On the CPU the
   D devices are XLA host devices, set before JAX starts by ``bench_sim``'s import (``--devices``
   read from the command line, else one device per core; the steps take theirs by mesh).

Any point that fails (out of memory, a compile error) is recorded in the JSON as an
``error`` of that point and the run goes on.

    python benchmarks/bench_scale.py                              # GPU: N = 1,048,576
    python benchmarks/bench_scale.py --count 1024 --devices 2 --json results/bench_scale_cpu.json
    python benchmarks/bench_scale.py --count 64 --horizon 0.2 --memory-batches 8,16 --repeats 1
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import resource
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# bench_sim splits the host CPU into --devices N XLA devices (else one per core) when imported,
# before JAX starts; the steps below pick their devices by explicit meshes.
from bench_sim import _batches, device_info, load_average, versions  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxslide.config import ConfigError, load_tune_config, with_overrides  # noqa: E402
from jaxslide.control.sliding_ds import ControllerParams  # noqa: E402
from jaxslide.sharding import batch_mesh, shard_scenarios  # noqa: E402
from jaxslide.simulate import simulate  # noqa: E402
from jaxslide.tune import gains as gain_map  # noqa: E402
from jaxslide.tune import optimizers  # noqa: E402
from jaxslide.tune.gradient import training_gradient  # noqa: E402
from jaxslide.tune.objective import eval_sim, evaluation_params  # noqa: E402
from jaxslide.tune.streams import scenario_stream  # noqa: E402
from jaxslide.tune.tuner import learning_rate_schedule  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "configs" / "tune_gpu.toml"
#: --count defaults: one tuning step of the issue's size on a GPU, a CPU-sized one else.
GPU_COUNT, CPU_COUNT = 1_048_576, 4096
#: --memory-batches defaults (compiled only, never run: their size costs no run time).
GPU_MEMORY_BATCHES, CPU_MEMORY_BATCHES = (16384, 65536, 262144), (256, 512, 1024)
#: After a warm-up call longer than this [s], one timed call instead of --repeats.
LONG_CALL_S = 10.0
#: The workloads whose memory per scenario is fitted.
MEMORY_WORKLOADS = ("forward", "reverse_remat", "forward_mode_clipped")


# ---------------------------------------------------------------------------------------
# Environment


def device_memory_stats(device=None):
    try:
        stats = (device or jax.devices()[0]).memory_stats()
    except Exception:  # noqa: BLE001 - backends without allocator stats
        return None
    return stats if stats and "peak_bytes_in_use" in stats else None


def memory_source() -> str:
    return "device_peak_bytes_in_use" if device_memory_stats() else "process_peak_rss"


def peak_memory_bytes(devices) -> list[int]:
    """The allocator's peak bytes of each of ``devices`` (GPU), else [the process's peak
    resident set] (CPU: one figure for all host devices)."""
    stats = [device_memory_stats(d) for d in devices]
    if all(stats):
        return [int(s["peak_bytes_in_use"]) for s in stats]
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return [int(rss if sys.platform == "darwin" else rss * 1024)]


def memory_limit_bytes():
    """(bytes one device may allocate, where the figure comes from): the allocator's
    ``bytes_limit`` on a GPU, else the host's physical memory."""
    stats = device_memory_stats()
    if stats and stats.get("bytes_limit"):
        return int(stats["bytes_limit"]), "device bytes_limit"
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"), "host physical memory"
    except (ValueError, OSError, AttributeError):
        return None, "unknown"


def _error(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}"


# ---------------------------------------------------------------------------------------
# Workloads


def tune_config(args):
    """The config of ``--config`` with ``--horizon`` (if given) replacing its horizon."""
    config = load_tune_config(args.config)
    if args.horizon is not None:
        sim = dataclasses.replace(config.run.sim, horizon=args.horizon)
        config = dataclasses.replace(config, run=dataclasses.replace(config.run, sim=sim))
    return config


def workload(config, name: str):
    """(jitted function, z or params) of a memory workload: ``forward`` (simulate, exact
    mode, metrics only), ``reverse_remat`` (the tuner's gradient with scenario_clip = 1:
    reverse mode, remat) or ``forward_mode_clipped`` (the tuner's gradient with the config's
    scenario_clip < 1)."""
    z0 = jnp.asarray(gain_map.to_unconstrained(config.run.params, config.settings.gains))
    if name == "forward":
        params = evaluation_params(config)
        params = params.replace(controller=params.controller.replace(mode="exact"))
        sim = eval_sim(config)
        return jax.jit(lambda p, s: simulate(p, s, sim).metrics), params
    if name == "reverse_remat":
        return training_gradient(with_overrides(config, scenario_clip=1.0)), z0
    if name == "forward_mode_clipped":
        if not config.settings.scenario_clip < 1.0:
            raise ValueError(f"tune.scenario_clip = {config.settings.scenario_clip}: the "
                             f"forward-mode clipped gradient needs scenario_clip < 1")
        return training_gradient(config), z0
    raise ValueError(name)


def scenarios_of(config, count: int):
    """``count`` scenarios of the config's distribution, the minibatch of step 0, on the
    default device, not sharded (the stream shards over the context mesh: one device)."""
    with jax.set_mesh(batch_mesh(jax.devices()[:1])):
        return scenario_stream(config, 0, count)


def pytree_bytes(tree) -> int:
    return int(sum(np.asarray(x).nbytes if not hasattr(x, "nbytes") else x.nbytes
                   for x in jax.tree_util.tree_leaves(tree)))


def compiled_bytes(compiled) -> dict:
    """argument, output, temp, alias and their total argument + output + temp [B]."""
    m = compiled.memory_analysis()
    out = {"argument": int(m.argument_size_in_bytes), "output": int(m.output_size_in_bytes),
           "temp": int(m.temp_size_in_bytes), "alias": int(m.alias_size_in_bytes)}
    out["total"] = out["argument"] + out["output"] + out["temp"]
    return out


def fit_line(ns, ys) -> dict:
    """Least-squares y = a + b n: a [B], b [B/scenario], the largest relative residual."""
    ns, ys = np.asarray(ns, float), np.asarray(ys, float)
    b, a = np.polyfit(ns, ys, 1)
    residual = float(np.max(np.abs(a + b * ns - ys) / ys))
    return {"a_bytes": float(a), "b_bytes_per_scenario": float(b),
            "max_relative_residual": residual}


def memory_per_scenario(args, config, mesh, keep=None) -> dict:
    """The memory fits of ``args.workloads`` at ``args.memory_batches`` (one device), each
    point's bytes and compile time, and the scenarios' bytes per scenario. ``keep``: a dict
    that receives the compiled executable of workload ``keep["name"]`` at batch
    ``keep["batch"]`` (the step's, where the step's count is one of the batches: compiled
    once)."""
    out = {}
    scen = {n: scenarios_of(config, n) for n in args.memory_batches}
    for name in args.workloads:
        points = []
        try:
            fn, first = workload(config, name)
        except Exception as e:  # noqa: BLE001
            out[name] = {"error": _error(e), "points": []}
            continue
        for n in args.memory_batches:
            try:
                t0 = time.perf_counter()
                with jax.set_mesh(mesh):
                    compiled = fn.lower(first, scen[n]).compile()
                points.append({"batch": n, "compile_s": time.perf_counter() - t0,
                               **compiled_bytes(compiled)})
                if keep is not None and (keep["name"], keep["batch"]) == (name, n):
                    keep.update(compiled=compiled, compile_s=points[-1]["compile_s"])
                del compiled
            except Exception as e:  # noqa: BLE001 - recorded, the run goes on
                points.append({"batch": n, "error": _error(e)})
            print(f"  memory {name:<21} batch {n:>8}: "
                  + (f"{points[-1]['total'] / 2**20:10.1f} MiB "
                     f"(compile {points[-1]['compile_s']:.1f} s)" if "error" not in points[-1]
                     else points[-1]["error"].splitlines()[0][:160]), flush=True)
        good = [p for p in points if "error" not in p]
        entry = {"points": points}
        if len(good) >= 2:
            entry.update(fit_line([p["batch"] for p in good], [p["total"] for p in good]))
        else:
            entry["error"] = "fewer than two batch sizes compiled: no fit"
        out[name] = entry
    per = [pytree_bytes(s) / n for n, s in scen.items()]
    out["scenarios"] = {"bytes_per_scenario": per[-1],
                        "points": [{"batch": n, "bytes": pytree_bytes(s)}
                                   for n, s in scen.items()]}
    return out


# ---------------------------------------------------------------------------------------
# The tuning step


def adam_step(config, gradient):
    """The tuner's Adam optimiser (:func:`jaxslide.tune.tuner._adam`) around ``gradient``
    (the AOT-compiled training gradient)."""
    s = config.settings
    z_range = tuple(float(gain_map.from_unit(u)) for u in (0.0, 1.0))
    return optimizers.adam(gradient, learning_rate_schedule(s), s.gradient_clip, z_range)


def time_step(config, compiled, z0, scen, args) -> dict:
    """The warm-up and the timed Adam steps: the compiled gradient called once (untimed but
    for ``warmup_s``; its objective and gradient are the reported ones), the optax update
    run once on that gradient (its small eager operations compile), then ``args.repeats``
    timed Adam steps from z0 (one after a warm-up longer than ``args.long_call``)."""
    t0 = time.perf_counter()
    value, grad = jax.block_until_ready(compiled(z0, scen))
    warm = time.perf_counter() - t0
    fixed = adam_step(config, lambda z, _: (value, grad))
    jax.block_until_ready(fixed.step(fixed.init(z0), None))
    optimizer = adam_step(config, compiled)
    state = optimizer.init(z0)
    timed = []
    for _ in range(1 if warm > args.long_call else args.repeats):
        t0 = time.perf_counter()
        new_state, _ = jax.block_until_ready(optimizer.step(state, scen))
        timed.append(time.perf_counter() - t0)
    return {"warmup_s": warm, "timed_s": timed, "step_s": statistics.median(timed),
            "timed_calls": len(timed), "objective": float(value),
            "gradient": np.asarray(grad, float).tolist(),
            "z_after": np.asarray(new_state.z, float).tolist(),
            "finite": bool(np.isfinite(float(value)) and np.all(np.isfinite(grad)))}


def step_workload(config) -> str:
    """The memory workload that is the config's training gradient."""
    return "forward_mode_clipped" if config.settings.scenario_clip < 1.0 else "reverse_remat"


def tuning_step(args, config, scen, devices, predicted=None, compiled=None) -> dict:
    """One Adam step of the config's training gradient over ``scen`` on ``devices`` (a
    ``batch_mesh`` of them, the scenarios sharded over it): compile, time, peak memory, the
    objective and gradient (for the comparison), or why it was not run. ``compiled``: the
    gradient already compiled for these shapes on one device (``{"compiled", "compile_s"}``
    from the memory fits), else it is compiled here."""
    n = int(scen.nominal_speed.shape[0])
    steps = config.run.sim.steps(ControllerParams().time_step)
    out = {"devices": len(devices), "count": n, "control_steps": steps}
    limit, source = memory_limit_bytes()
    if predicted is not None:
        out["predicted_bytes"] = predicted
        out["memory_limit_bytes"], out["memory_limit_source"] = limit, source
        per_device = predicted / len(devices)
        if limit and per_device > limit and not args.force:
            out["fits"] = False
            out["needed_devices"] = math.ceil(predicted / limit)
            out["error"] = (f"does not fit: the memory fit predicts {predicted / 2**30:.2f} GiB "
                            f"for {n} scenarios on {len(devices)} device(s), over the "
                            f"{limit / 2**30:.2f} GiB limit ({source}); it needs at least "
                            f"{out['needed_devices']} such devices (--devices), or fewer "
                            f"scenarios per pass (--force runs it anyway)")
            return out
        out["fits"] = True
    mesh = batch_mesh(devices)
    try:
        with jax.set_mesh(mesh):
            sharded = jax.block_until_ready(shard_scenarios(scen, mesh))
            gradient, z0 = workload(config, step_workload(config))
            if compiled is not None and "compiled" in compiled and len(devices) == 1:
                out["compile_s"] = compiled["compile_s"]
                out["compiled_in"] = "memory fit (same workload and batch)"
                compiled = compiled.pop("compiled")
            else:
                t0 = time.perf_counter()
                compiled = gradient.lower(z0, sharded).compile()
                out["compile_s"] = time.perf_counter() - t0
            out["compiled_bytes"] = compiled_bytes(compiled)
            out.update(time_step(config, compiled, z0, sharded, args))
        out["steps_per_s"] = n * steps / out["step_s"]
        out["peak_memory_bytes"] = peak_memory_bytes(devices)
    except Exception as e:  # noqa: BLE001 - out of memory, non-finite gradient: recorded
        out["error"] = _error(e)
        out["peak_memory_bytes"] = peak_memory_bytes(devices)
    return out


def compare(one: dict, many: dict) -> dict:
    """The D-device step against the one-device step: largest relative differences of the
    objective and of the gradient (each component over the gradient's largest magnitude),
    and the time ratio one / D."""
    if "error" in one or "error" in many:
        return {"error": "a step failed: no comparison"}
    g1, gd = np.asarray(one["gradient"]), np.asarray(many["gradient"])
    scale = max(float(np.max(np.abs(g1))), 1e-300)
    return {
        "objective_rel_diff": abs(many["objective"] - one["objective"])
                              / max(abs(one["objective"]), 1e-300),
        "gradient_max_rel_diff": float(np.max(np.abs(gd - g1))) / scale,
        "gradient_componentwise_rel_diff": float(np.max(np.abs(gd - g1)
                                                        / np.maximum(np.abs(g1), 1e-300))),
        "speedup": one["step_s"] / many["step_s"],
    }


# ---------------------------------------------------------------------------------------
# Driver


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=DEFAULT_CONFIG,
                    help="tune config (default configs/tune_gpu.toml)")
    ap.add_argument("--count", type=int, default=None,
                    help=f"scenarios of the timed tuning step (default {GPU_COUNT:,} on a GPU, "
                         f"{CPU_COUNT} on the CPU)")
    ap.add_argument("--horizon", type=float, default=None,
                    help="simulated time [s] (default: the config's)")
    ap.add_argument("--memory-batches", type=_batches, default=None,
                    help="comma-separated batch sizes of the memory fits, at least two "
                         f"(default {','.join(map(str, GPU_MEMORY_BATCHES))} on a GPU, "
                         f"{','.join(map(str, CPU_MEMORY_BATCHES))} on the CPU)")
    ap.add_argument("--workloads", type=lambda t: [x.strip() for x in t.split(",") if x.strip()],
                    default=list(MEMORY_WORKLOADS),
                    help=f"comma-separated memory workloads, from {list(MEMORY_WORKLOADS)} "
                         f"(default all)")
    ap.add_argument("--no-memory", action="store_true",
                    help="skip the memory fits (the step is then run without a prediction)")
    ap.add_argument("--no-step", action="store_true", help="skip the tuning step")
    ap.add_argument("--devices", type=int, default=1,
                    help="also run the step split over this many devices (on the CPU: XLA "
                         "host devices, set before jax starts; default 1: no split)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed steps, median reported (default 3)")
    ap.add_argument("--long-call", type=float, default=LONG_CALL_S,
                    help=f"after a warm-up step longer than this [s], one timed step "
                         f"(default {LONG_CALL_S:g})")
    ap.add_argument("--force", action="store_true",
                    help="run the step even where the memory fit predicts it does not fit")
    ap.add_argument("--json", type=Path, default=None, help="write the results to this file")
    args = ap.parse_args(argv)
    if not 1 <= args.devices <= len(jax.devices()):
        ap.error(f"--devices {args.devices}: this process has {len(jax.devices())} device(s) "
                 f"(give 1 to {len(jax.devices())}; on the CPU pass --devices on the command "
                 f"line so it is set before jax starts)")
    gpu = jax.default_backend() != "cpu"
    if args.count is None:
        args.count = GPU_COUNT if gpu else CPU_COUNT
    if args.memory_batches is None:
        args.memory_batches = list(GPU_MEMORY_BATCHES if gpu else CPU_MEMORY_BATCHES)
    if args.count < 1:
        ap.error(f"--count {args.count}: give a positive number of scenarios")
    if not args.no_memory and (len(set(args.memory_batches)) < 2
                               or min(args.memory_batches) < 1):
        ap.error(f"--memory-batches {','.join(map(str, args.memory_batches))}: give at least "
                 f"two different positive batch sizes")
    args.memory_batches = sorted(set(args.memory_batches))
    unknown = [w for w in args.workloads if w not in MEMORY_WORKLOADS]
    if not args.workloads or unknown or len(set(args.workloads)) != len(args.workloads):
        ap.error(f"--workloads {','.join(args.workloads)!r}: give distinct names from "
                 f"{list(MEMORY_WORKLOADS)}" + (f" (unknown: {', '.join(unknown)})"
                                                if unknown else ""))
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: give an integer >= 1")
    if not args.long_call > 0:
        ap.error(f"--long-call {args.long_call}: give a positive number of seconds")
    try:
        args.tune = tune_config(args)
    except (ConfigError, OSError, ValueError) as e:
        ap.error(f"--config {args.config} / --horizon {args.horizon}: {e}")
    dt = ControllerParams().time_step
    if not args.tune.run.sim.horizon >= dt:
        ap.error(f"--horizon {args.horizon}: give at least one control period ({dt} s)")
    return args


def _mib(x):
    return "-" if x is None else f"{x / 2**20:.1f}"


def _print_summary(report: dict) -> None:
    mem = report.get("memory")
    if mem:
        print("memory per scenario (memory_analysis: argument + output + temp), a + b·N:")
        print(f"  {'workload':<22} {'a [MiB]':>9} {'b [kB/scenario]':>16} {'max resid':>10}")
        for name in MEMORY_WORKLOADS:
            if name not in mem:
                continue
            m = mem[name]
            if "b_bytes_per_scenario" in m:
                print(f"  {name:<22} {_mib(m['a_bytes']):>9} "
                      f"{m['b_bytes_per_scenario'] / 1e3:16.3f} "
                      f"{m['max_relative_residual']:10.2e}")
            else:
                print(f"  {name:<22} error: {m['error'].splitlines()[0][:120]}")
        print(f"  scenarios (the Scenarios pytree): "
              f"{mem['scenarios']['bytes_per_scenario']:.0f} B/scenario")
    for key in ("step", "step_devices"):
        s = report.get(key)
        if s is None:
            continue
        label = f"tuning step, {s['count']} scenarios x {s['control_steps']} control steps on " \
                f"{s['devices']} device(s)"
        if "error" in s:
            print(f"{label}: {s['error'].splitlines()[0][:300]}")
            continue
        peak = ", ".join(_mib(b) for b in s["peak_memory_bytes"])
        pred = s.get("predicted_bytes")
        print(f"{label}: compile {s['compile_s']:.1f} s, step {s['step_s']:.3f} s "
              f"({s['timed_calls']} timed), {s['steps_per_s']:.3e} scenario-steps/s, peak "
              f"{peak} MiB, compiled {_mib(s['compiled_bytes']['total'])} MiB per device"
              + ("" if pred is None else
                 f" (fit predicted {_mib(pred / s['devices'])} MiB per device)"))
    c = report.get("comparison")
    if c is not None:
        if "error" in c:
            print(f"comparison: {c['error']}")
        else:
            print(f"{report['step_devices']['devices']} devices vs 1: objective rel diff "
                  f"{c['objective_rel_diff']:.2e}, gradient max rel diff "
                  f"{c['gradient_max_rel_diff']:.2e}, speedup {c['speedup']:.2f}x")


def main(argv=None) -> dict:
    args = parse_args(argv)
    config = args.tune
    dev = device_info()
    sim = config.run.sim
    steps = sim.steps(ControllerParams().time_step)
    print(f"jaxslide scale benchmark — {dev['platform']} ({dev['device_kind']}), "
          f"{dev['device_count']} device(s), {dev['cpu_count']} CPU cores, jax {jax.__version__}")
    print(f"config {args.config}; horizon {sim.horizon} s ({steps} control steps), substeps "
          f"{sim.substeps}, latency {sim.latency_steps}; gains {list(config.settings.gains)}; "
          f"scenario_clip {config.settings.scenario_clip}; step over {args.count} scenarios; "
          f"peak memory: {memory_source()}", flush=True)
    load_start = load_average()
    report = {
        "benchmark": "jaxslide scale (memory per scenario, one tuning step)",
        "device": dev,
        "versions": versions(),
        "config": {
            "config": str(args.config), "horizon": sim.horizon, "control_steps": steps,
            "substeps": sim.substeps, "latency": sim.latency_steps,
            "gains": list(config.settings.gains),
            "scenario_clip": config.settings.scenario_clip,
            "gradient": ("forward-mode clipped (clipped_gradient)"
                         if config.settings.scenario_clip < 1.0 else "reverse mode, remat"),
            "count": args.count, "memory_batches": args.memory_batches,
            "memory_workloads": list(args.workloads),
            "devices": args.devices, "repeats": args.repeats,
            "long_call_s": args.long_call,
            "timing": (f"median of {args.repeats} Adam steps (gradient + optax update) "
                       f"after one warm-up call of the gradient, jax.block_until_ready; 1 "
                       f"after a warm-up over {args.long_call} s"),
            "memory": "compiled.memory_analysis(): argument + output + temp bytes",
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
        },
        "peak_memory_source": memory_source(),
    }
    one_device = batch_mesh(jax.devices()[:1])
    fit = None
    keep = {"name": step_workload(config), "batch": args.count}
    if not args.no_memory:
        print("memory per scenario:", flush=True)
        report["memory"] = memory_per_scenario(args, config, one_device,
                                               None if args.no_step else keep)
        fit = report["memory"].get(step_workload(config))
    if not args.no_step:
        t0 = time.perf_counter()
        scen = scenarios_of(config, args.count)
        report["scenario_generation_s"] = time.perf_counter() - t0
        report["scenario_bytes"] = pytree_bytes(scen)

        def predicted(devices):
            if fit is None or "b_bytes_per_scenario" not in fit:
                return None
            return fit["a_bytes"] * devices + fit["b_bytes_per_scenario"] * args.count

        report["step"] = tuning_step(args, config, scen, jax.devices()[:1], predicted(1),
                                     keep)
        if args.devices > 1:
            report["step_devices"] = tuning_step(args, config, scen,
                                                 jax.devices()[:args.devices],
                                                 predicted(args.devices))
            report["comparison"] = compare(report["step"], report["step_devices"])
    report["load_average"] = {"start": load_start, "end": load_average()}
    _print_summary(report)
    if args.json is not None:
        import json

        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}", flush=True)
    return report


if __name__ == "__main__":
    main()
