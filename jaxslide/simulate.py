"""Closed-loop batched simulation: sensor → estimator → controller → physics (SPEC §6–7).

``simulate(params, scenarios, config)`` runs every scenario for the whole horizon with one
``lax.scan`` over 200 Hz control periods, ``vmap``ped over the batch, and returns the
SPEC §7 metrics per scenario (and, with ``config.record``, the trajectories). Each control
period: read the sensor, estimate the contact wrench, compute the planner's nominal command,
run the controller, push the command through the latency queue, and integrate the physics
``config.substeps`` times.

The physics backend, the planner and the estimator are stages chosen by name in
:class:`SimConfig` (:mod:`jaxslide.stages`); this module does not know which one runs.

Performance notes (``benchmarks/bench_sim.py`` measures them; numbers in the README): on the CPU
backend the batch is simulated in sequential sub-batches small enough that XLA keeps every
reduction in its own loop fusions (see :data:`CPU_MAX_REDUCE_ELEMENTS`); the sensor noise is
drawn :data:`NOISE_CHUNK` control periods at a time, vectorised, so that its memory does not
grow with the horizon (:func:`scan_periods`); and without ``config.remat``
the physics sub-steps are unrolled. None of this changes the model: the results are those
of a plain ``vmap`` over the batch up to float rounding (XLA:CPU rounding already depends on
the batch size; with sub-steps rolled, i.e. with remat, the results equal a plain ``vmap`` at
the sub-batch size bit for bit in our checks).

Several devices: the batch is split over the ``"scenarios"`` axis of a device mesh
(``jax.shard_map``; :mod:`jaxslide.sharding`), each device running the code above,
sub-batches included, on its own N / D scenarios; with one device nothing changes.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from jax.sharding import PartitionSpec

from jaxslide import sharding, stages
from jaxslide.control.linear_ds import LinearDS
from jaxslide.control.planner import PlannerView
from jaxslide.control.sliding_ds import ControllerParams, controller_step, init_controller_state
from jaxslide.metrics import (MetricConfig, Metrics, finalize_metrics, init_metric_state,
                              update_metric_state)
from jaxslide.model.params import PlantParams
from jaxslide.model.scenarios import Scenarios, with_pedestrian_model
from jaxslide.noise import check_supported, normal_rows
from jaxslide.pytree import pytree_dataclass
from jaxslide.ranges import SIMULATION
from jaxslide.validate import check_fields


@pytree_dataclass
class SimParams:
    """Everything that may be tuned or perturbed: controller gains, the backend's plant
    parameters, the planner's parameters, and the learned estimator's weights (None for the
    ``ideal`` and ``raw`` estimators; see :mod:`jaxslide.estimation.estimators`). ``plant``
    and ``planner`` are of the types the stages named by :class:`SimConfig` take
    (``params_type``; the defaults: the planar backend's and the linear DS's), checked
    before tracing."""

    controller: ControllerParams = ControllerParams()
    plant: PlantParams = PlantParams()
    planner: LinearDS = LinearDS()
    estimator: object = None


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static simulation settings (part of the jit cache key).

    horizon: simulated time [s];  substeps: physics steps per control period
    latency_steps: command latency in control periods (sensing + estimation + bus)
    estimator, backend, planner: stage names (:mod:`jaxslide.stages`): the contact estimator,
        the physics backend and the high-level planner
    mjcf: a robot's MJCF file for ``backend="mjx"`` ("": Qolo's generated model; the contract
        is in :mod:`jaxslide.model.mjx_backend`), checked when the config is made
    record: also return per-step trajectories (memory ∝ batch × horizon)
    remat: rematerialise each control period in the backward pass (memory ∝ horizon ×
        carry only, at about one extra forward pass)
    unroll: control periods per iteration of the loop over the horizon (``lax.scan``'s
        ``unroll``). The results do not depend on it beyond float rounding; the speed does
        (fewer loop iterations, fusion across periods; a longer compile)
    """

    horizon: float = 10.0
    substeps: int = 4
    latency_steps: int = 3
    estimator: str = "ideal"
    backend: str = "planar"
    planner: str = "linear_ds"
    mjcf: str = ""
    record: bool = False
    remat: bool = False
    unroll: int = 1
    metrics: MetricConfig = MetricConfig()

    def __post_init__(self):
        check_fields("simulation", self, SIMULATION)
        stages.check_names(self.backend, self.planner, self.estimator)
        if self.mjcf and self.backend != "mjx":
            raise ValueError(f"simulation.mjcf = {self.mjcf!r} needs backend = 'mjx' (backend is "
                             f"{self.backend!r})")
        if self.mjcf:
            stages.backend_of(self)  # reads and checks the file: its errors come now

    def steps(self, time_step: float) -> int:
        return int(round(self.horizon / time_step))


@pytree_dataclass
class Trajectory:
    """Per-control-step record of one scenario (T = horizon steps; batch axis in front).

    time: (T,) [s];  pose: (T, 3);  velocity: (T, 2) (v, ω);  command: (T, 2) controller
    output;  nominal: (T, 2) planner command;  ped_position: (T, P, 2)
    ped_force: (T, P) normal contact force [N];  contact_angle: (T, P) true γ [rad]
    raw_wrench: (T, 6) F/T reading (offset included);  estimated_wrench: (T, 3) estimator output;
    true_wrench: (T, 3) rigid-bumper wrench;  active: (T,) controller activation
    """

    time: jnp.ndarray
    pose: jnp.ndarray
    velocity: jnp.ndarray
    command: jnp.ndarray
    nominal: jnp.ndarray
    ped_position: jnp.ndarray
    ped_force: jnp.ndarray
    contact_angle: jnp.ndarray
    raw_wrench: jnp.ndarray
    estimated_wrench: jnp.ndarray
    true_wrench: jnp.ndarray
    active: jnp.ndarray


@pytree_dataclass
class SimResult:
    metrics: Metrics
    trajectory: Trajectory | None = None


#: Physics sub-steps are unrolled when there are at most this many and ``config.remat`` is
#: off (XLA then fuses across sub-steps: a faster forward pass on the CPU). With remat (the
#: gradient configuration) the rolled loop is kept: its backward pass compiles to faster code.
MAX_UNROLLED_SUBSTEPS = 8


def planner_view(scenario: Scenarios, ped_position, ped_velocity) -> PlannerView:
    """What the planner sees of ``scenario`` with the pedestrians at ``ped_position``,
    ``ped_velocity`` (P, 2)."""
    return PlannerView(attractor=scenario.attractor, max_speed=scenario.nominal_speed,
                       ped_position=ped_position, ped_velocity=ped_velocity,
                       ped_radius=scenario.ped_radius, ped_visible=scenario.ped_visible)


def start_distance(params: SimParams, scenarios: Scenarios, config: SimConfig) -> jnp.ndarray:
    """(N,) distance from the planner's tracked point to the attractor at t = 0 [m] (the
    scale of the ``progress`` metric)."""
    point = stages.get_planner(config.planner).tracked_point
    start = jax.vmap(point, in_axes=(None, 0))(params.planner, scenarios.robot_pose)
    return jnp.linalg.norm(scenarios.attractor - start, axis=-1)


#: Control periods whose sensor noise is drawn together (:func:`scan_periods`): the noise in
#: memory is this many periods' per scenario (with threefry's temporaries about 3 kB in
#: float32), whatever the horizon.
NOISE_CHUNK = 32
#: ``jax.named_scope`` of the loops over the control periods (:func:`scan_periods`).
HORIZON_SCOPE = "horizon"


def scan_periods(body, carry, key, n_steps: int, unroll: int = 1):
    """``lax.scan(body, carry, noise)`` over ``n_steps`` control periods, with ``noise`` the
    scenario's sensor noise ``jax.random.normal(key, (n_steps, 6))``, row k fed to period k,
    drawn :data:`NOISE_CHUNK` periods at a time (:func:`jaxslide.noise.normal_rows`: the same
    numbers, bit for bit) inside an outer loop over the chunks, so that no (n_steps, 6) array
    is made. Returns (carry, stacked outputs of ``body`` over the n_steps periods)."""
    check_supported()
    dtype = jnp.result_type(float)
    chunk = min(NOISE_CHUNK, n_steps)
    full, rest = divmod(n_steps, chunk)

    def run_chunk(carry, start, count):
        with jax.named_scope("sensor_noise"):
            rows = normal_rows(key, start, count, 6, dtype)
        return jax.lax.scan(body, carry, rows, unroll=max(1, min(unroll, count)))

    # The loops over the horizon carry this name in the compiled program's metadata, by which
    # benchmarks/roofline.py finds them.
    with jax.named_scope(HORIZON_SCOPE):
        if full == 1:
            carry, out = run_chunk(carry, 0, chunk)
        else:
            carry, out = jax.lax.scan(lambda c, i: run_chunk(c, i * chunk, chunk), carry,
                                      jnp.arange(full, dtype=jnp.int32))
            out = jax.tree_util.tree_map(lambda x: x.reshape((full * chunk,) + x.shape[2:]),
                                         out)
        if rest:
            carry, tail = run_chunk(carry, full * chunk, rest)
            out = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), out, tail)
    return carry, out


def rollout(params: SimParams, scenario: Scenarios, config: SimConfig) -> SimResult:
    """Simulate one scenario (no batch axis). See :func:`simulate`."""
    backend = stages.backend_of(config)
    planner = stages.get_planner(config.planner)
    estimator = stages.get_estimator(config.estimator)
    ctrl = params.controller
    dt_control = ctrl.time_step
    dt = dt_control / config.substeps
    n_steps = config.steps(dt_control)
    # The plant's corrections to the generated pedestrians, where its type has them (the
    # planar and MJX backends' PlantParams; another backend's plant type may not).
    pedestrian = getattr(params.plant, "pedestrian", None)
    if pedestrian is not None:
        scenario = with_pedestrian_model(pedestrian, scenario)
    plant_state = backend.init(params.plant, scenario)
    pose0 = scenario.robot_pose
    nominal0 = planner.command(params.planner, pose0, jnp.zeros((), pose0.dtype),
                               planner_view(scenario, scenario.ped_position,
                                            scenario.ped_velocity))
    unroll = (config.substeps if config.substeps <= MAX_UNROLLED_SUBSTEPS and not config.remat
              else 1)
    carry0 = (
        plant_state,
        init_controller_state(nominal0),
        estimator.init(params.estimator),
        # The latency queue as a tuple of (2,) commands: shifting it moves no data.
        (nominal0,) * config.latency_steps,
        init_metric_state(planner.tracked_point(params.planner, pose0), scenario.attractor,
                          scenario.ped_position.shape[0]),
    )

    def control_period(carry, noise):
        plant_state, ctrl_state, est_state, queue, mstate = carry
        # Fields of the observation that nothing uses (the raw reading with the ideal
        # estimator and no record) are not computed: XLA removes them.
        obs = backend.observe(params.plant, scenario, plant_state, noise)
        # The runtime removes the sensor offset at start-up (averaging while out of contact);
        # its residual, noise / sqrt(samples), is neglected here.
        calibrated = obs.wrench - obs.offset
        est_state, wrench = estimator.step(params.estimator, est_state, calibrated,
                                           obs.true_wrench, obs.wrench_noise)
        nominal = planner.command(params.planner, obs.pose, obs.time,
                                  planner_view(scenario, obs.ped_position, obs.ped_velocity))
        ctrl_state, command = controller_step(ctrl, ctrl_state, wrench, nominal)
        if config.latency_steps > 0:
            applied, queue = queue[0], queue[1:] + (command,)
        else:
            applied = command

        def sub(state, _):
            return backend.step(params.plant, scenario, state, applied, dt), None

        new_plant, _ = jax.lax.scan(sub, plant_state, None, length=config.substeps,
                                    unroll=unroll)
        mstate = update_metric_state(
            config.metrics, mstate, time=obs.time, dt=dt_control,
            force_limit=ctrl.sliding.force_limit, activation_force=ctrl.sliding.activation_force,
            ped_forces=obs.ped_force, on_arc=obs.on_arc, speed=obs.velocity[0],
            point=planner.tracked_point(params.planner, obs.pose), attractor=scenario.attractor)
        record = None
        if config.record:
            record = Trajectory(
                time=obs.time, pose=obs.pose, velocity=obs.velocity, command=command,
                nominal=nominal, ped_position=obs.ped_position, ped_force=obs.ped_force,
                contact_angle=obs.contact_angle, raw_wrench=obs.wrench,
                estimated_wrench=wrench, true_wrench=obs.true_wrench, active=ctrl_state.active)
        return (new_plant, ctrl_state, est_state, queue, mstate), record

    body = jax.checkpoint(control_period) if config.remat else control_period
    carry, trajectory = scan_periods(body, carry0, scenario.key, n_steps, config.unroll)
    metrics = finalize_metrics(carry[-1], horizon=n_steps * dt_control, dt=dt_control,
                               force_limit=ctrl.sliding.force_limit, attractor=scenario.attractor)
    return SimResult(metrics=metrics, trajectory=trajectory)


#: On the CPU backend the batch is simulated in sequential sub-batches (``lax.map``) such that
#: no reduction of the forward pass has an input of this many elements or more: XLA:CPU
#: hands larger reductions to YNNPACK, which is several times slower than XLA's own loop
#: fusions for the size-2 and size-3 reductions of the per-scenario physics (|d|, v·n over the
#: (P, 2) pedestrian arrays, the (P, 3) wrench sums; README, "Benchmarks"). Other backends
#: simulate the whole batch at once.
CPU_MAX_REDUCE_ELEMENTS = 4096


def sub_batch_size(n: int, n_pedestrians: int) -> int:
    """Scenarios per sequential sub-batch when a device simulates n scenarios with
    ``n_pedestrians`` each: n (one batch) except on the CPU, where it keeps every reduction
    under :data:`CPU_MAX_REDUCE_ELEMENTS`."""
    if jax.default_backend() != "cpu":
        return n
    # Largest per-scenario reduced arrays: (P, 2) positions; with bystanders also the (P, 3)
    # wrenches summed over P (with one pedestrian that sum is a no-op).
    width = 2 * n_pedestrians if n_pedestrians == 1 else 3 * n_pedestrians
    limit = max(1, (CPU_MAX_REDUCE_ELEMENTS - 1) // width)
    count = -(-n // limit)
    return -(-n // count)


def _pad_batch(tree, size: int):
    """(N, ...) leaves -> (size, ...), size >= N; the padding repeats scenario 0."""
    def pad(x):
        extra = size - x.shape[0]
        if not extra:
            return x
        return jnp.concatenate([x, jnp.broadcast_to(x[:1], (extra,) + x.shape[1:])], 0)

    return jax.tree_util.tree_map(pad, tree)


def _simulate_on_device(params: SimParams, scenarios: Scenarios, config: SimConfig) -> SimResult:
    """The batch (or one device's part of it) on one device: a ``vmap`` over the scenarios,
    on the CPU in sequential sub-batches (``lax.map``; see :data:`CPU_MAX_REDUCE_ELEMENTS`)."""
    run = jax.vmap(rollout, in_axes=(None, 0, None))
    n = scenarios.nominal_speed.shape[0]
    size = sub_batch_size(n, scenarios.ped_position.shape[1])
    if size >= n:
        return run(params, scenarios, config)
    count = -(-n // size)
    subs = jax.tree_util.tree_map(lambda x: x.reshape((count, size) + x.shape[1:]),
                                  _pad_batch(scenarios, count * size))
    out = jax.lax.map(lambda sub: run(params, sub, config), subs)
    return jax.tree_util.tree_map(lambda x: x.reshape((count * size,) + x.shape[2:])[:n], out)


def simulate(params: SimParams, scenarios: Scenarios, config: SimConfig = SimConfig()) -> SimResult:
    """Run every scenario of the batch (leading axis N) under the same parameters (jitted;
    ``simulate.lower`` is the jitted function's). The stages and the parameters are checked
    first, on the concrete values where they are (:func:`jaxslide.stages.check_stages`).

    Returns :class:`SimResult` whose metrics have shape (N,) and, with ``config.record``,
    trajectories of shape (N, T, ...).

    With several devices the batch is split over the ``"scenarios"`` axis of
    :func:`jaxslide.sharding.simulation_mesh` (``shard_map``): each device runs its N / D
    scenarios with the one-device code, sub-batches included, and the results keep the
    batch's sharding (a batch of fewer than :data:`MIN_SCENARIOS_PER_DEVICE` × D scenarios
    runs unsplit). N not a multiple of D is padded with copies of scenario 0 and cut back
    (see :mod:`jaxslide.sharding`). Per scenario the results are those of one device up to
    float rounding (which depends on the batch size, as with the CPU sub-batches).
    """
    stages.check_stages(config, params)
    return _simulate(params, scenarios, config)


#: A batch split over D devices needs at least this many scenarios per device; a smaller one
#: runs on one device: for a few scenarios the split's synchronisation costs more than it
#: saves (on the 2-core CPU the split pays from 4 scenarios per device; README, "Benchmarks").
MIN_SCENARIOS_PER_DEVICE = 3


@functools.partial(jax.jit, static_argnames=("config",))
def _simulate(params: SimParams, scenarios: Scenarios, config: SimConfig) -> SimResult:
    mesh = sharding.simulation_mesh()
    devices = sharding.batch_devices(mesh)
    n = scenarios.nominal_speed.shape[0]
    if devices == 1 or n < MIN_SCENARIOS_PER_DEVICE * devices:
        return _simulate_on_device(params, scenarios, config)
    padded = -(-n // devices) * devices
    batch = PartitionSpec(sharding.BATCH_AXIS)
    # Parameters replicated (shard_map's transpose sums their gradient over the devices);
    # scenarios and results split along N. check_vma=False: the loops' initial carries
    # (zeros) are the same on every device and their updates are not, which the
    # device-variance typing would reject without a pcast in every model's initial state.
    per_device = jax.shard_map(functools.partial(_simulate_on_device, config=config),
                               mesh=mesh, in_specs=(PartitionSpec(), batch), out_specs=batch,
                               check_vma=False)
    out = per_device(params, _pad_batch(scenarios, padded))
    if padded == n:
        return out
    return jax.tree_util.tree_map(lambda x: x[:n], out)


simulate.lower = _simulate.lower
