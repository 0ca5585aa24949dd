"""Simulator throughput benchmark: batched forward and gradient vs a per-scenario Python loop.

Measures, for each physics backend (``--backend planar,mjx``, default ``planar``) and each
batch size, the throughput of ``simulate`` (forward, metrics only) and of
``jax.value_and_grad`` of a tuning loss with respect to the sliding-DS gains, in
*scenario-control-steps per second* (batch × horizon control periods / wall time; one control
period is 5 ms of one scenario, ``--substeps`` physics sub-steps), together with the JIT compile
time of each and the peak memory. In the same run it times the baseline a user without
batching would write: for the planar backend a jitted single-scenario rollout called once per
scenario in a Python loop; for MuJoCo (``--c-baseline``, on by default when ``mjx`` is
benchmarked) MuJoCo's C engine stepping the same model over the same scenarios one at a time,
in two rows:

- ``mujoco_plant_step``: :class:`jaxslide.model.mujoco_c.MujocoPlant` ``.step`` per physics
  sub-step (the same applied forces from a jitted JAX call, then ``mj_forward``, the sensor
  path, ``mj_Euler``), physics only: the wheel command held at the scenario's nominal speed
  (v, ω) = (v_nominal, 0), no estimator or controller;
- ``mj_step_frozen``: the engine's own bound, ``mujoco.mj_step(model, data, nstep)`` of the
  same model with the applied forces frozen at those of the first sub-step.

Both are reported in physics sub-steps per second and, converted with ``--substeps``
sub-steps per control period, in the same scenario-control-steps per second as the batched
rows; the report's ``ratios`` divide the batched rows by them (and MJX by planar).

    python benchmarks/bench_sim.py                       # batches 1, 64, 1024, 4096; 2 s
    python benchmarks/bench_sim.py --json results/bench_sim.json
    python benchmarks/bench_sim.py --quick               # smoke run: batches 1, 64; 0.5 s
    python benchmarks/bench_sim.py --devices 2           # each batch split over 2 devices
    python benchmarks/bench_sim.py --backend planar,mjx --batches 256,1024 --horizon 1
    python benchmarks/bench_sim.py --crowd --batches 256,1024   # 8 pedestrians vs 1
    python benchmarks/bench_sim.py --crowd --planners linear_ds,modulated_ds,vo_assist
    python benchmarks/bench_sim.py --roofline --batches 4096 --horizon 1   # + cost per step

Roofline (``--roofline``): for each compiled forward and gradient function, XLA's cost
analysis per scenario-control-step (flops, transcendentals, bytes accessed) with every
``while`` loop counted its trip count (XLA's own numbers count a loop body once; see
``benchmarks/roofline.py``), the kernels per control period of the whole batch, the measured
time per control period over that count (the time per kernel: a launch-bound loop shows the
launch latency), and, where the device's peak HBM bandwidth and FP32 flop rate are known
(``roofline.DEVICE_PEAKS``: H100 SXM and PCIe, H200; else ``--peak-bandwidth`` and
``--peak-flops``), the bound min(bandwidth / bytes, flop rate / flops) per step in
scenario-steps/s and the fraction of it the timed throughput reaches: in each row's
``forward_roofline`` and ``grad_roofline`` (an ``error`` entry where the analysis failed),
and a table after the rows.

A batch whose compilation or run fails on the device (out of memory) is recorded as a row
with an ``error`` and no numbers; larger batches of the same backend are then skipped
(recorded likewise), and the run goes on.

Crowd (``--crowd``): each backend's rows are timed per batch, one after the other, on the
usual single-pedestrian scenarios (the rows above, unchanged: linear DS) and then, once per
planner of ``--planners`` (default ``linear_ds``; any of :data:`jaxslide.stages.PLANNERS`:
``linear_ds``, ``modulated_ds``, ``vo_assist``), on crowd scenarios with 8 pedestrians: the
``[scenarios]`` table of ``configs/crowd.toml`` (Experiment B: the target, a screen, two
crossers, two counter-flowing walkers, two standing bystanders), its count and seed replaced
by the benchmark's. Same batches, horizon, workloads (forward and gradient, the same loss) and
timing. Each planner's parameters (:func:`crowd_planner_params`): the crowd config's
``[planner]`` table for the planner its ``[simulation]`` names (the table parametrises that
planner only, as in ``jaxslide simulate``), else the defaults of the planner's
``params_type``. The report's ``crowd`` holds the crowd rows per planner and ``ratios`` their
throughput over the single-pedestrian row timed right before them
(``<backend>_crowd_<planner>_over_single``, forward and gradient per batch); for
``linear_ds`` also under the key of the reports before ``--planners``
(``<backend>_crowd_over_single``, ``crowd.results``, ``backends.<b>.crowd_results``). The
linear DS sees no one, so its ratio is the physics' and the metrics' cost of 8 pedestrians;
the avoiding planners add their own cost per scenario-step (the simulation is branch-free:
its cost depends on the shapes, not on where the pedestrians are). The crowd rows' peak
memory is the process peak, the single rows' included.

Timing: each function is compiled ahead of time (``lower().compile()``, timed as the compile
time), called ``--warmup`` times (default once) to warm up, then called ``--repeats`` times
with ``jax.block_until_ready``; the median is reported. After a warm-up call longer than
``--long-call`` seconds (default 10; the MJX gradient on a CPU) one timed call is made instead
of ``--repeats``, so that such points cost two calls, not 1 + repeats. Peak memory is the device allocator's ``peak_bytes_in_use`` where
the backend reports it (GPU), else the process's peak resident set size (CPU); both are peaks
of the whole process so far, so with batches in increasing order each row is dominated by its
own batch (a later backend's rows include the earlier backends' peaks). The compiled
executable's own temporary buffer size (``memory_analysis``) is reported beside it where
available. The C rows' JAX calls run on the host CPU device (on a GPU machine too: a jitted
call per sub-step on the GPU would time the transfers, not the engine).

The planar backend needs only numpy and jax; ``mjx`` and the C rows need ``mujoco`` and
``mujoco-mjx``.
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


def _requested_devices(argv):
    """``--devices N`` read before jax starts (the CPU device count must be set first); None
    where it is not given (all devices: on the CPU one per core)."""
    for i, a in enumerate(argv):
        if a == "--devices" and i + 1 < len(argv):
            return int(argv[i + 1])
        if a.startswith("--devices="):
            return int(a.split("=", 1)[1])
    return None


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from jaxslide import startup  # noqa: E402  (imports no JAX backend)

# Split the host CPU into one XLA device per core, or into --devices N (ignored by GPU
# backends; XLA_FLAGS / JAX_NUM_CPU_DEVICES, where set, win), as the jaxslide program does.
try:
    startup.set_cpu_devices(_requested_devices(sys.argv) or startup.host_cores())
except ValueError:  # a bad --devices value: parse_args reports it
    pass

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import roofline  # noqa: E402  (benchmarks/roofline.py)
from jaxslide import stages  # noqa: E402
from jaxslide.control.sliding_ds import ControllerParams  # noqa: E402
from jaxslide.config.read import read_toml  # noqa: E402
from jaxslide.config.run import planner_from_dict, scenario_config_from_dict  # noqa: E402
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios  # noqa: E402
from jaxslide.sharding import batch_mesh, shard_scenarios  # noqa: E402
from jaxslide.simulate import SimConfig, SimParams, rollout, simulate  # noqa: E402
from jaxslide.validate import ConfigError  # noqa: E402

DEFAULT_BATCHES = (1, 64, 1024, 4096)
QUICK_BATCHES = (1, 64)
#: Backend benchmarked when ``--backend`` is not given (the report's schema is then the one of
#: the planar-only benchmark: its ``results`` and ``baseline`` at the top level).
DEFAULT_BACKENDS = ("planar",)
#: The C rows' scenarios and horizon [s] (``--c-count``, ``--c-horizon``): seconds of wall time.
C_COUNT, C_HORIZON = 8, 0.5
QUICK_C_COUNT, QUICK_C_HORIZON = 2, 0.1
#: After a warm-up call longer than this [s], one timed call instead of ``--repeats``
#: (``--long-call``).
LONG_CALL_S = 10.0
#: The crowd scenarios of ``--crowd``: this file's [scenarios] table (count and seed replaced).
CROWD_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "crowd.toml"
#: The crowd rows' planner when ``--planners`` is not given (and the single rows' always).
DEFAULT_PLANNER = "linear_ds"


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


def mujoco_versions() -> dict:
    """The MuJoCo packages' versions (for reports with the ``mjx`` backend or the C rows)."""
    from importlib import metadata

    from jaxslide.model import mjx_backend

    out = {"mujoco": mjx_backend.mujoco.__version__}
    try:
        out["mujoco_mjx"] = metadata.version("mujoco-mjx")
    except metadata.PackageNotFoundError:
        out["mujoco_mjx"] = "unknown"
    return out


def load_average():
    """(1, 5, 15)-minute load averages of the host, None where the OS has none: on a shared
    machine they say how many cores the benchmark really had."""
    try:
        return list(os.getloadavg())
    except (AttributeError, OSError):
        return None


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


def time_samples(fn, *args, repeats: int, warmup: int = 1,
                 long_call: float = float("inf")) -> list[float]:
    """Wall times [s] of the timed calls of ``fn(*args)``: ``warmup`` untimed calls, then
    ``repeats`` timed ones, or only one where a warm-up call took longer than ``long_call``
    [s] (a call that long varies little from one call to the next; the first call, which may
    carry one-off costs, is still not timed)."""
    for _ in range(warmup):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        if time.perf_counter() - t0 > long_call:
            repeats = 1
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return times


def time_call(fn, *args, repeats: int, warmup: int = 1) -> float:
    """Median wall time [s] of ``fn(*args)`` after ``warmup`` calls."""
    return statistics.median(time_samples(fn, *args, repeats=repeats, warmup=warmup))


# ---------------------------------------------------------------------------------------
# Workloads


def tuning_loss(sliding, params: SimParams, scenarios, config: SimConfig):
    """Mean over scenarios of (mean_force - F_n)²/100 + peak_force/100 + transient_time."""
    p = params.replace(controller=params.controller.replace(sliding=sliding))
    m = simulate(p, scenarios, config).metrics
    per = ((m.mean_force - sliding.force_limit) ** 2 / 100.0 + m.peak_force / 100.0
           + m.transient_time)
    return jnp.mean(per)


def make_workloads(config: SimConfig, grad_config: SimConfig, forward_mode: str,
                   planner=None):
    """The forward and gradient parameters and functions; ``planner``: SimParams.planner
    (None: the default linear DS), of the type of the planner the configs name."""
    extra = {} if planner is None else {"planner": planner}
    fwd_params = SimParams(controller=ControllerParams(mode=forward_mode), **extra)
    grad_params = SimParams(controller=ControllerParams(mode="smooth"), **extra)

    def forward(params, scenarios):
        return simulate(params, scenarios, config).metrics

    value_and_grad = jax.value_and_grad(tuning_loss)

    def gradient(sliding, params, scenarios):
        return value_and_grad(sliding, params, scenarios, grad_config)

    def single(params, scenario):
        return rollout(params, scenario, config).metrics

    return fwd_params, grad_params, forward, gradient, single


def sim_configs(args, backend: str, planner: str = DEFAULT_PLANNER):
    """The forward and the gradient :class:`SimConfig` of ``backend`` and ``planner``."""
    common = {"horizon": args.horizon, "substeps": args.substeps,
              "latency_steps": args.latency, "backend": backend, "planner": planner,
              "unroll": args.unroll}
    return SimConfig(**common), SimConfig(**common, remat=args.remat)


def bench_row(args, scen, b: int, n_steps: int, fwd_params, grad_params, forward, gradient,
              timing: dict) -> dict:
    """One batch's row: the forward and (unless ``--no-grad``) the gradient workload on the
    batch ``scen`` of ``b`` scenarios, compiled, timed and checked for finite gradients."""
    sliding = grad_params.controller.sliding
    row = {"batch": b}
    compiled, row["compile_s"] = compile_timed(forward, fwd_params, scen)
    row["forward_temp_mb"] = temp_memory_mb(compiled)
    samples = time_samples(compiled, fwd_params, scen, **timing)
    row["forward_s"] = t = statistics.median(samples)
    row["forward_timed_calls"] = len(samples)
    row["forward_steps_per_s"] = b * n_steps / t
    if args.roofline:
        row["forward_roofline"] = roofline_point(args, compiled, b, n_steps, t)
    del compiled
    if not args.no_grad:
        compiled, row["grad_compile_s"] = compile_timed(gradient, sliding, grad_params, scen)
        row["grad_temp_mb"] = temp_memory_mb(compiled)
        samples = time_samples(compiled, sliding, grad_params, scen, **timing)
        row["grad_s"] = t = statistics.median(samples)
        row["grad_timed_calls"] = len(samples)
        row["grad_steps_per_s"] = b * n_steps / t
        if args.roofline:
            row["grad_roofline"] = roofline_point(args, compiled, b, n_steps, t)
        value, grads = compiled(sliding, grad_params, scen)
        row["grad_finite"] = bool(np.isfinite(float(value)) and all(
            np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads)))
        del compiled
    else:
        row.update(grad_compile_s=None, grad_temp_mb=None, grad_s=None, grad_timed_calls=0,
                   grad_steps_per_s=None, grad_finite=None)
    row["peak_memory_mb"] = peak_memory_mb()
    return row


def roofline_point(args, compiled, b: int, n_steps: int, seconds: float) -> dict:
    """:func:`roofline.roofline` of one compiled workload; a failed analysis is recorded as
    ``{"error": ...}`` (the timing stands)."""
    try:
        return roofline.roofline(compiled, b, n_steps, seconds, args.peaks,
                                 devices=args.devices)
    except Exception as e:  # noqa: BLE001 - an analysis failure must not lose the row
        return {"error": f"{type(e).__name__}: {e}"}


#: The numeric fields of a row, None in a row whose batch failed (:func:`error_row`).
ROW_FIELDS = ("compile_s", "forward_temp_mb", "forward_s", "forward_steps_per_s",
              "grad_compile_s", "grad_temp_mb", "grad_s", "grad_steps_per_s", "grad_finite",
              "peak_memory_mb")


def error_row(b: int, error: str) -> dict:
    """The row of a batch that failed (or was skipped): its ``error`` and no numbers."""
    return {"batch": b, "error": error, **dict.fromkeys(ROW_FIELDS),
            "forward_timed_calls": 0, "grad_timed_calls": 0}


def out_of_memory(error: str) -> bool:
    return "RESOURCE_EXHAUSTED" in error or "out of memory" in error.lower()


def crowd_scenarios(count: int, seed: int):
    """``count`` crowd scenarios of ``seed``: the [scenarios] table of :data:`CROWD_CONFIG`
    with its count and seed replaced."""
    table = {**read_toml(CROWD_CONFIG)["scenarios"], "count": count, "seed": seed}
    return generate_scenarios(scenario_config_from_dict(table))


def crowd_planner_params(names, config_path: Path = CROWD_CONFIG) -> dict:
    """``{name: (SimParams.planner, source)}`` for each planner name of ``names``: the
    ``[planner]`` table of the crowd config for the planner its ``[simulation]`` names
    (default ``linear_ds``; :func:`jaxslide.config.run.planner_from_dict`, which checks the
    fields against that planner's type), else the defaults of the planner's ``params_type``.
    ``source`` says which. Raises :class:`~jaxslide.validate.ConfigError` naming the file for
    a bad table."""
    data = read_toml(config_path)
    simulation = data.get("simulation", {})
    named = simulation.get("planner", DEFAULT_PLANNER) if isinstance(simulation, dict) \
        else DEFAULT_PLANNER
    table = data.get("planner")
    out = {}
    for name in names:
        params_type = stages.get_planner(name).params_type
        if table is not None and name == named:
            try:
                out[name] = (planner_from_dict(table, name),
                             f"configs/{config_path.name} [planner]")
            except ConfigError as e:
                raise ConfigError(f"{config_path}: {e}") from None
        else:
            out[name] = (params_type(), f"defaults of {params_type.__name__}")
    return out


def planner_values(params) -> dict:
    """The fields of a planner's parameter dataclass as JSON numbers (bool for a flag)."""
    import dataclasses

    out = {}
    for f in dataclasses.fields(params):
        v = getattr(params, f.name)
        out[f.name] = v if isinstance(v, bool) else float(v)
    return out


def pedestrian_count(scenarios) -> int:
    """P of a scenario batch (its ``ped_position`` is (N, P, 2))."""
    return int(scenarios.ped_position.shape[1])


def bench_backend(args, backend: str, scen_all, crowd_all=None) -> dict:
    """The batched rows of one backend (and, for planar, the Python-loop baseline): a dict with
    ``results`` (one row per batch), ``largest_batch`` and, for planar, ``baseline``,
    ``baseline_steps_per_s`` and ``speedup_vs_baseline``. With ``crowd_all`` (crowd
    scenarios) also ``crowd_results_by_planner``: ``{planner: rows}``, the same rows on them
    with each planner of ``args.planners`` (parameters ``args.planner_params``), each batch's
    timed right after the single-pedestrian row of that batch; and, where ``linear_ds`` is
    one of them, ``crowd_results``: its rows (the key of the reports before ``--planners``)."""
    config, grad_config = sim_configs(args, backend)
    n_steps = config.steps(ControllerParams().time_step)
    fwd_params, grad_params, forward, gradient, single = make_workloads(
        config, grad_config, args.forward_mode)
    timing = {"repeats": args.repeats, "warmup": args.warmup, "long_call": args.long_call}
    crowd_workloads = {}
    if crowd_all is not None:
        for name in args.planners:
            crowd_workloads[name] = make_workloads(*sim_configs(args, backend, name),
                                                   args.forward_mode,
                                                   args.planner_params[name][0])[:4]

    oom = []  # the first error that ran out of memory: larger batches are skipped

    def rows_of(scenarios, b, workloads):
        if oom:
            return error_row(b, f"skipped: a smaller batch ran out of memory ({oom[0]})")
        try:
            scen = jax.block_until_ready(shard_scenarios(scenarios.take(slice(0, b)),
                                                         args.mesh))
            return bench_row(args, scen, b, n_steps, *workloads, timing)
        except (jax.errors.JaxRuntimeError, MemoryError) as e:
            error = f"{type(e).__name__}: {e}"
            if out_of_memory(error):
                oom.append(f"batch {b}")
            print(f"batch {b}: {error.splitlines()[0][:200]}", flush=True)
            return error_row(b, error)

    results = []
    by_planner = {name: [] for name in crowd_workloads}
    for b in sorted(set(args.batches)):
        results.append(rows_of(scen_all, b, (fwd_params, grad_params, forward, gradient)))
        _print_row(results[-1], "single" if crowd_all is not None else None)
        for name, workloads in crowd_workloads.items():
            by_planner[name].append(rows_of(crowd_all, b, workloads))
            _print_row(by_planner[name][-1], f"crowd {name}")
    timed = [r for r in results if r["forward_steps_per_s"] is not None] or results
    out = {"results": results, "largest_batch": timed[-1]["batch"]}
    if crowd_all is not None:
        out["crowd_results_by_planner"] = by_planner
        if DEFAULT_PLANNER in by_planner:
            out["crowd_results"] = by_planner[DEFAULT_PLANNER]
    if backend != "planar":
        return out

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
    out.update(
        baseline={
            "description": "jitted single-scenario rollout called per scenario in a Python loop",
            "scenarios": nb,
            "compile_s": base_compile,
            "seconds": base_t,
            "per_scenario_ms": 1e3 * base_t / nb,
        },
        baseline_steps_per_s=baseline,
        speedup_vs_baseline=(timed[-1]["forward_steps_per_s"] / baseline
                             if timed[-1]["forward_steps_per_s"] is not None else None))
    return out


# ---------------------------------------------------------------------------------------
# MuJoCo C, one scenario at a time


def host_cpu_device():
    """The host's CPU device for the C rows' JAX calls; the default device where the CPU
    platform is not initialised (``JAX_PLATFORMS`` without ``cpu``)."""
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return jax.devices()[0]


def c_baseline(args, scen_all) -> dict:
    """MuJoCo C stepping the MJX backend's model over the first ``args.c_count`` scenarios of
    ``scen_all``, one at a time, ``args.c_horizon`` seconds each, the wheel command held at
    (nominal speed, 0): :class:`~jaxslide.model.mujoco_c.MujocoPlant` ``.step`` per sub-step,
    and ``mj_step`` with the applied forces frozen at the first sub-step's. Model building
    (per scenario) is timed apart from the stepping (``setup_s``); the first scenario is
    stepped once untimed first (the JAX calls' compilation)."""
    from jaxslide.model import mujoco_c

    mujoco = mujoco_c.mujoco
    dt_control = ControllerParams().time_step
    dt = dt_control / args.substeps
    control_steps = round(args.c_horizon / dt_control)
    n_sub = control_steps * args.substeps
    device = host_cpu_device()
    count = args.c_count
    with jax.default_device(device):
        plant = jax.device_put(SimParams().plant, device)
        scenarios = [jax.device_put(jax.tree_util.tree_map(lambda x, i=i: x[i], scen_all),
                                    device) for i in range(count)]
        commands = [np.array([float(s.nominal_speed), 0.0]) for s in scenarios]

        t0 = time.perf_counter()
        warm = mujoco_c.MujocoPlant(plant, scenarios[0], dt)
        warm.step(commands[0])
        warm.observe(np.zeros(6))
        warm_s = time.perf_counter() - t0

        def build():
            t0 = time.perf_counter()
            plants = [mujoco_c.MujocoPlant(plant, s, dt) for s in scenarios]
            return plants, time.perf_counter() - t0

        plants, setup = build()
        t0 = time.perf_counter()
        for p, command in zip(plants, commands):
            for _ in range(n_sub):
                p.step(command)
        step_s = time.perf_counter() - t0
        step_finite = all(np.all(np.isfinite(p.state())) for p in plants)

        # The engine's bound: one step sets the applied forces (kept by MuJoCo between steps),
        # then mj_step n_sub times inside the engine.
        frozen, frozen_setup = build()
        for p, command in zip(frozen, commands):
            p.step(command)
        t0 = time.perf_counter()
        for p in frozen:
            mujoco.mj_step(p.model, p.data, nstep=n_sub)
        frozen_s = time.perf_counter() - t0
        frozen_finite = all(np.all(np.isfinite(p.data.qpos)) and np.all(np.isfinite(p.data.qvel))
                            for p in frozen)

    def rates(seconds):
        return {"seconds": seconds, "substeps_per_s": count * n_sub / seconds,
                "steps_per_s": count * control_steps / seconds}

    return {
        "description": "MuJoCo C stepping the MJX backend's model, one scenario at a time",
        "scenarios": count,
        "horizon": args.c_horizon,
        "control_steps": control_steps,
        "substeps": args.substeps,
        "timestep": dt,
        "command": "(nominal_speed, 0) held: physics only, no estimator or controller",
        "unit": "steps_per_s: scenario-control-steps per second (substeps_per_s / substeps)",
        "jax_device": f"{device.platform} ({device.device_kind})",
        "first_step_s": warm_s,
        "mujoco_plant_step": {
            "description": "MujocoPlant.step per sub-step: jitted JAX applied forces, "
                           "mj_forward, the sensor path (jitted JAX), mj_Euler",
            "setup_s": setup, "finite": step_finite, **rates(step_s)},
        "mj_step_frozen": {
            "description": "mujoco.mj_step(model, data, nstep) with qfrc_applied/xfrc_applied "
                           "frozen at the first sub-step's forces (the engine's own bound)",
            "setup_s": frozen_setup, "finite": frozen_finite, **rates(frozen_s)},
    }


C_ROWS = ("mujoco_plant_step", "mj_step_frozen")


def paired_ratios(rows: list[dict], reference: list[dict]) -> list[dict]:
    """Per batch that both lists of rows have: the forward and gradient throughput of
    ``rows`` over ``reference``'s (gradient None where either has none)."""
    ref = {r["batch"]: r for r in reference}
    out = []
    for r in rows:
        p = ref.get(r["batch"])
        if p is None or r["forward_steps_per_s"] is None or p["forward_steps_per_s"] is None:
            continue
        grad = (r["grad_steps_per_s"] / p["grad_steps_per_s"]
                if r["grad_steps_per_s"] and p["grad_steps_per_s"] else None)
        out.append({"batch": r["batch"],
                    "forward": r["forward_steps_per_s"] / p["forward_steps_per_s"],
                    "grad": grad})
    return out


def ratios(backends: dict, c_rows: dict | None) -> dict:
    """Throughput ratios, per batch: each backend other than planar over planar (forward and
    gradient), each backend's forward over each C row (the C rows have no gradient), and,
    where a backend has ``crowd_results`` (``--crowd``), its crowd rows over its
    single-pedestrian rows: ``<backend>_crowd_<planner>_over_single`` per planner of
    ``crowd_results_by_planner``, and ``<backend>_crowd_over_single`` for ``crowd_results``
    (the linear DS's rows, the key of the reports before ``--planners``)."""
    out = {}
    planar = backends.get("planar", {}).get("results", [])
    for name, bench in backends.items():
        if name != "planar" and planar:
            out[f"{name}_over_planar"] = paired_ratios(bench["results"], planar)
        if c_rows is not None:
            out[f"{name}_over_c"] = [
                {"batch": r["batch"], **{f"forward_over_{c}": r["forward_steps_per_s"]
                                         / c_rows[c]["steps_per_s"] for c in C_ROWS}}
                for r in bench["results"] if r["forward_steps_per_s"] is not None]
        if "crowd_results" in bench:
            out[f"{name}_crowd_over_single"] = paired_ratios(bench["crowd_results"],
                                                             bench["results"])
        for planner, rows in bench.get("crowd_results_by_planner", {}).items():
            out[f"{name}_crowd_{planner}_over_single"] = paired_ratios(rows, bench["results"])
    return out


# ---------------------------------------------------------------------------------------
# Driver


def run(args, scen_all, crowd_all=None) -> dict:
    """Every backend's rows (:func:`bench_backend`) under the report's schema: the first
    backend's ``results`` (and planar's baseline) at the top level as in the planar-only
    benchmark, every backend's under ``backends``. With ``crowd_all`` each backend's entry
    has its crowd rows too, and the report a ``crowd`` entry: the crowd scenarios' source,
    both pedestrian counts, the planners with their parameters and the first backend's
    crowd rows per planner (``results_by_planner``; ``planner`` and ``results``: the linear
    DS's, where it was timed, as in the reports before ``--planners``)."""
    config, grad_config = sim_configs(args, args.backend[0])
    n_steps = config.steps(ControllerParams().time_step)
    backends = {}
    for name in args.backend:
        print(f"backend {name}:", flush=True)
        print((f"{'case':<{LABEL_WIDTH}} " if crowd_all is not None else "") + _HEADER,
              flush=True)
        backends[name] = bench_backend(args, name, scen_all, crowd_all)
    first = backends[args.backend[0]]
    report = {
        "benchmark": "jaxslide.simulate",
        "unit": "scenario-control-steps per second",
        "device": device_info(),
        "versions": versions(),
        "config": {
            "backends": list(args.backend),
            "horizon": config.horizon,
            "control_steps": n_steps,
            "control_rate_hz": 1.0 / ControllerParams().time_step,
            "substeps": config.substeps,
            "latency": config.latency_steps,
            "estimator": config.estimator,
            "forward_mode": args.forward_mode,
            "grad_mode": "smooth",
            "grad_method": "reverse mode: jax.value_and_grad of the loss (every backend)",
            "grad_remat": grad_config.remat,
            "grad_wrt": "SimParams.controller.sliding",
            "loss": "mean((mean_force - F_n)^2/100 + peak_force/100 + transient_time)",
            "scenario_seed": args.seed,
            "repeats": args.repeats,
            "warmup": args.warmup,
            "long_call_s": args.long_call,
            "timing": (f"median wall time of {args.repeats} calls after {args.warmup} warm-up "
                       f"call(s), jax.block_until_ready; 1 call after a warm-up call over "
                       f"{args.long_call} s"),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
        },
        "peak_memory_source": memory_source(),
        "results": first["results"],
        "largest_batch": first["largest_batch"],
        "backends": backends,
    }
    if crowd_all is not None:
        report["crowd"] = {
            "scenarios": f"the [scenarios] table of configs/{CROWD_CONFIG.name}, count and "
                         f"seed replaced by the benchmark's",
            "pedestrians": pedestrian_count(crowd_all),
            "single_pedestrians": pedestrian_count(scen_all),
            "single_planner": config.planner,
            "planners": list(args.planners),
            "planner_params": {name: {"source": source, "values": planner_values(p)}
                               for name, (p, source) in args.planner_params.items()},
            "results_by_planner": first["crowd_results_by_planner"],
        }
        if "crowd_results" in first:
            report["crowd"].update(planner=DEFAULT_PLANNER, results=first["crowd_results"])
    if "planar" in backends:
        planar = backends["planar"]
        report.update(baseline=planar["baseline"],
                      baseline_steps_per_s=planar["baseline_steps_per_s"],
                      speedup_vs_baseline=planar["speedup_vs_baseline"])
    return report


# ---------------------------------------------------------------------------------------
# Output


_HEADER = (f"{'batch':>6} {'fwd steps/s':>12} {'grad steps/s':>13} {'fwd compile':>12} "
           f"{'grad compile':>13} {'peak MB':>9}")


#: Width of the first column of the crowd table (single, crowd <planner>).
LABEL_WIDTH = len("crowd modulated_ds")


def _fmt(x, spec):
    return "-" if x is None else format(x, spec)


def _print_row(row, label: str | None = None):
    """One row of the table; ``label`` (``--crowd``: single or crowd <planner>) in a first
    column."""
    def seconds(x):
        return f"{'-':>12}" if x is None else f"{x:11.2f}s"

    print(("" if label is None else f"{label:<{LABEL_WIDTH}} ")
          + f"{row['batch']:>6} {_fmt(row['forward_steps_per_s'], '12.3e')} "
          f"{_fmt(row['grad_steps_per_s'], '13.3e'):>13} {seconds(row['compile_s'])} "
          f"{seconds(row.get('grad_compile_s')):>13} {_fmt(row['peak_memory_mb'], '9.0f')}",
          flush=True)


def _print_summary(report: dict) -> None:
    crowd = report.get("crowd")
    if crowd is not None:
        sources = "; ".join(f"{k}: {v['source']}" for k, v in crowd["planner_params"].items())
        print(f"crowd: {crowd['pedestrians']} pedestrians per scenario ({crowd['scenarios']}) "
              f"against {crowd['single_pedestrians']}; planners ({sources}); "
              f"crowd_<planner>_over_single = crowd throughput / single-pedestrian (linear DS) "
              f"throughput")
    if "baseline" in report:
        b = report["baseline"]
        print(f"baseline (Python loop over {b['scenarios']} jitted single-scenario planar "
              f"rollouts): {report['baseline_steps_per_s']:.3e} steps/s "
              f"({b['per_scenario_ms']:.2f} ms/scenario)")
        print(f"batched forward at batch {report['backends']['planar']['largest_batch']} vs "
              f"baseline: {_fmt(report['speedup_vs_baseline'], '.1f')}x")
    c = report.get("c_baseline")
    if c is not None:
        print(f"MuJoCo C, {c['scenarios']} scenarios one at a time, {c['horizon']} s each "
              f"({c['substeps']} sub-steps per control step):")
        for name in C_ROWS:
            r = c[name]
            print(f"  {name:<18} {r['steps_per_s']:.3e} steps/s "
                  f"({r['substeps_per_s']:.3e} sub-steps/s)")
    if "roofline" in report:
        _print_roofline(report)
    for key, rows in report.get("ratios", {}).items():
        for r in rows:
            parts = ", ".join(f"{k} {_fmt(v, '.3g')}" for k, v in r.items() if k != "batch")
            print(f"{key} at batch {r['batch']}: {parts}")


def _print_roofline(report: dict) -> None:
    """The roofline table: per backend, batch and workload, XLA's bytes and flops per
    scenario-step, kernels per control period, time per kernel, the bound and the fraction."""
    peaks = report["roofline"]["peaks"]
    print(f"roofline ({peaks['device_kind']}: bandwidth "
          f"{_fmt(peaks['bandwidth_bytes_per_s'], '.3g')} B/s, FP32 "
          f"{_fmt(peaks['flops_per_s'], '.3g')} flop/s; {peaks['source']}); per scenario-step:")
    print(f"{'backend':<8} {'batch':>7} {'work':<8} {'bytes':>9} {'flops':>9} {'loop bytes':>10} "
          f"{'kernels':>8} {'us/kernel':>9} {'steps/s':>10} {'bound':>10} {'by':>9} "
          f"{'fraction':>8}")
    for name, bench in report["backends"].items():
        for row in bench["results"]:
            for work in ("forward", "grad"):
                r = row.get(f"{work}_roofline")
                if r is None:
                    continue
                head = f"{name:<8} {row['batch']:>7} {work:<8}"
                if "error" in r:
                    print(f"{head} error: {r['error'].splitlines()[0][:120]}")
                    continue
                us = None if r["seconds_per_kernel"] is None else 1e6 * r["seconds_per_kernel"]
                print(f"{head} {r['per_step']['bytes accessed']:9.4g} "
                      f"{r['per_step']['flops']:9.4g} {r['loop_per_step']['bytes accessed']:10.4g} "
                      f"{r['kernels_per_period']:8.1f} {_fmt(us, '.3g'):>9} "
                      f"{r['steps_per_s']:10.3e} {_fmt(r['bound_steps_per_s'], '.3e'):>10} "
                      f"{_fmt(r['bound_by'], '>9'):>9} {_fmt(r['fraction_of_bound'], '.3g'):>8}")


def _batches(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give comma-separated integers") from None


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backend", type=lambda s: [x.strip() for x in s.split(",") if x.strip()],
                    default=list(DEFAULT_BACKENDS),
                    help=f"comma-separated physics backends, benchmarked in this order, from "
                         f"{stages.backend_names()} (default planar)")
    ap.add_argument("--batches", type=_batches, default=None,
                    help="comma-separated batch sizes (default 1,64,1024,4096)")
    ap.add_argument("--horizon", type=float, default=None,
                    help="simulated time [s] (default 2.0 = 400 control steps)")
    ap.add_argument("--substeps", type=int, default=SimConfig.substeps)
    ap.add_argument("--unroll", type=int, default=SimConfig.unroll,
                    help="control periods per loop iteration (SimConfig.unroll; default "
                         f"{SimConfig.unroll})")
    ap.add_argument("--latency", type=int, default=SimConfig.latency_steps,
                    help="command latency in control periods")
    ap.add_argument("--forward-mode", choices=("exact", "smooth"), default="exact",
                    help="controller mode of the forward benchmark (gradient: always smooth)")
    ap.add_argument("--remat", action=argparse.BooleanOptionalAction, default=True,
                    help="SimConfig(remat=...) for the gradient (default on)")
    ap.add_argument("--no-grad", action="store_true", help="skip the gradient benchmark")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed calls per point, median reported (default 5)")
    ap.add_argument("--warmup", type=int, default=1,
                    help="untimed warm-up calls per point (default 1)")
    ap.add_argument("--long-call", type=float, default=LONG_CALL_S,
                    help=f"after a warm-up call longer than this [s], time one call instead of "
                         f"--repeats (default {LONG_CALL_S:g})")
    ap.add_argument("--baseline-count", type=int, default=None,
                    help="scenarios in the planar Python-loop baseline (default 64)")
    ap.add_argument("--baseline-repeats", type=int, default=1,
                    help="timed passes over the baseline's scenarios (median)")
    ap.add_argument("--c-baseline", action=argparse.BooleanOptionalAction, default=None,
                    help="time MuJoCo C stepping the same scenarios one at a time (default: on "
                         "when mjx is benchmarked)")
    ap.add_argument("--c-count", type=int, default=None,
                    help=f"scenarios of the C rows (default {C_COUNT}; --quick {QUICK_C_COUNT})")
    ap.add_argument("--c-horizon", type=float, default=None,
                    help=f"simulated time per scenario of the C rows [s] (default {C_HORIZON}; "
                         f"--quick {QUICK_C_HORIZON})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--crowd", action="store_true",
                    help="also time every batch on crowd scenarios with 8 pedestrians "
                         f"(configs/{CROWD_CONFIG.name}'s [scenarios]) right after the "
                         "single-pedestrian row, and report crowd / single throughput")
    ap.add_argument("--planners", type=lambda s: [x.strip() for x in s.split(",") if x.strip()],
                    default=None,
                    help=f"with --crowd: comma-separated planners the crowd rows are timed "
                         f"with, once each, from {sorted(stages.PLANNERS)} (default "
                         f"{DEFAULT_PLANNER}; parameters: configs/{CROWD_CONFIG.name}'s "
                         f"[planner] for the planner its [simulation] names, else the "
                         f"planner's defaults)")
    ap.add_argument("--quick", action="store_true",
                    help="smoke run: batches 1,64, horizon 0.5 s, 2 repeats, 8 baseline "
                         f"scenarios, C rows {QUICK_C_COUNT} scenarios of {QUICK_C_HORIZON} s")
    ap.add_argument("--json", type=Path, default=None, help="write the results to this file")
    ap.add_argument("--roofline", action="store_true",
                    help="also report XLA's cost per scenario-step (flops, bytes), the kernels "
                         "per control period, the device's roofline bound and the fraction "
                         "of it reached (benchmarks/roofline.py)")
    ap.add_argument("--peak-bandwidth", type=float, default=None,
                    help="with --roofline: the device's peak memory bandwidth [B/s] (default: "
                         "the data sheet's for a known GPU, else unknown)")
    ap.add_argument("--peak-flops", type=float, default=None,
                    help="with --roofline: the device's peak FP32 rate [flop/s] (default: "
                         "the data sheet's for a known GPU, else unknown)")
    ap.add_argument("--devices", type=int, default=None,
                    help="split each batch over this many devices (on the CPU: XLA host "
                         "devices; default: all, on the CPU one per core)")
    args = ap.parse_args(argv)
    if args.devices is None:
        args.devices = len(jax.devices())
    if not 1 <= args.devices <= len(jax.devices()):
        ap.error(f"--devices {args.devices}: this process has {len(jax.devices())} device(s)"
                 f" (on the CPU pass --devices on the command line so it is set before jax "
                 f"starts)")
    unknown = [b for b in args.backend if b not in stages.backend_names()]
    if not args.backend or unknown:
        ap.error(f"--backend {','.join(args.backend)!r}: "
                 f"{'unknown ' + ', '.join(unknown) if unknown else 'empty'}; give a comma "
                 f"list of {stages.backend_names()}")
    if len(set(args.backend)) != len(args.backend):
        ap.error(f"--backend {','.join(args.backend)!r}: a backend is named twice")
    if args.planners is not None and not args.crowd:
        ap.error(f"--planners {','.join(args.planners)!r}: only used with --crowd (the "
                 f"single-pedestrian rows always run the {DEFAULT_PLANNER} planner)")
    args.planners = [DEFAULT_PLANNER] if args.planners is None else args.planners
    unknown = [p for p in args.planners if p not in stages.PLANNERS]
    if not args.planners or unknown:
        ap.error(f"--planners {','.join(args.planners)!r}: "
                 f"{'unknown ' + ', '.join(unknown) if unknown else 'empty'}; give a comma "
                 f"list of {sorted(stages.PLANNERS)}")
    if len(set(args.planners)) != len(args.planners):
        ap.error(f"--planners {','.join(args.planners)!r}: a planner is named twice")
    try:
        args.planner_params = crowd_planner_params(args.planners) if args.crowd else {}
    except (ConfigError, OSError) as e:
        ap.error(f"--crowd: {e}")
    for flag, value in (("--peak-bandwidth", args.peak_bandwidth),
                        ("--peak-flops", args.peak_flops)):
        if value is not None and not args.roofline:
            ap.error(f"{flag} {value:g}: only used with --roofline")
        if value is not None and not value > 0:
            ap.error(f"{flag} {value:g}: give a positive rate")
    args.peaks = roofline.device_peaks(args.peak_bandwidth, args.peak_flops)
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
    if args.c_baseline is None:
        args.c_baseline = "mjx" in args.backend
    if args.c_count is None:
        args.c_count = QUICK_C_COUNT if q else C_COUNT
    if args.c_horizon is None:
        args.c_horizon = QUICK_C_HORIZON if q else C_HORIZON
    if not args.batches or min(args.batches) < 1:
        ap.error("--batches: give positive integers")
    dt_control = ControllerParams().time_step
    if not args.horizon >= dt_control:
        ap.error(f"--horizon {args.horizon}: give at least one control period ({dt_control} s)")
    for flag, value, low in (("--substeps", args.substeps, 1), ("--repeats", args.repeats, 1),
                             ("--warmup", args.warmup, 0), ("--latency", args.latency, 0),
                             ("--baseline-count", args.baseline_count, 1),
                             ("--c-count", args.c_count, 1)):
        if value < low:
            ap.error(f"{flag} {value}: give an integer >= {low}")
    if not args.long_call > 0:
        ap.error(f"--long-call {args.long_call}: give a positive number of seconds")
    if args.c_baseline and not args.c_horizon >= dt_control:
        ap.error(f"--c-horizon {args.c_horizon}: give at least one control period "
                 f"({dt_control} s)")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    dev = device_info()
    print(f"jaxslide simulate benchmark — {dev['platform']} ({dev['device_kind']}), "
          f"{dev['cpu_count']} CPU cores, jax {jax.__version__}")
    print(f"backends {','.join(args.backend)}; horizon {args.horizon} s, substeps "
          f"{args.substeps}, latency {args.latency}, forward mode {args.forward_mode}, "
          f"gradient smooth (reverse mode, remat={args.remat}); throughput in "
          f"scenario-control-steps/s; peak memory: {memory_source()}")
    load_start = load_average()
    count = max(args.batches)
    if "planar" in args.backend:
        count = max(count, args.baseline_count)
    if args.c_baseline:
        count = max(count, args.c_count)
    scen_all = generate_scenarios(ScenarioConfig(count=count, seed=args.seed))
    crowd_all = crowd_scenarios(max(args.batches), args.seed) if args.crowd else None
    with jax.set_mesh(args.mesh):
        report = run(args, scen_all, crowd_all)
    report["config"]["mesh_devices"] = args.devices
    report["config"]["unroll"] = args.unroll
    if args.c_baseline:
        report["c_baseline"] = c_baseline(args, scen_all)
    if "mjx" in args.backend or args.c_baseline:
        report["versions"].update(mujoco_versions())
    report["ratios"] = ratios(report["backends"], report.get("c_baseline"))
    if args.roofline:
        report["roofline"] = {
            "peaks": args.peaks, "devices": args.devices,
            "per_step": "cost of one call with every while loop run its known trip count, "
                        "/ (batch x control steps)",
            "loop_per_step": "the control-period loops only (set-up and metrics excluded)",
            "kernels_per_period": "kernel launches per control period of the whole batch",
            "bound": "devices x min(peak bandwidth / bytes accessed, peak FP32 rate / flops) "
                     "per scenario-step (per_step)"}
    report["load_average"] = {"start": load_start, "end": load_average()}
    _print_summary(report)
    if args.json is not None:
        write_json(args.json, report)
    return report


if __name__ == "__main__":
    main()
