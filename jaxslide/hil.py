"""Hardware in the loop without hardware: the robot's runtime, as its own process with its real
drivers, closing the loop around a simulated Qolo (issue 12 §6, issue 13).

    jaxslide hil --bundle FILE|paper [--speed 1.0 --angle 0.52 ...] [--mode lockstep|realtime]
                 [--plant planar|mujoco] [--fault KIND --fault-at S] --out DIR

The plant (:data:`PLANTS`): ``planar``, jaxslide's planar backend in JAX (the default), or
``mujoco``, MuJoCo's C engine stepping the MJX backend's MJCF
(:class:`jaxslide.model.mujoco_c.MujocoPlant`: per physics sub-step the jitted JAX forces, then
``mj_forward`` and ``mj_Euler``), the simulator users of MuJoCo expect behind a HIL rig. Either
is stepped ``SimConfig.substeps`` physics sub-steps per control period; the JAX reference
simulation beside the run uses the same model (``backend="planar"`` or ``"mjx"``,
:data:`REFERENCE_BACKEND`), so the comparison is like for like.

What talks to what (every link is the real protocol, faked only at the device's own level):

- **F/T sensor**: a pseudo-terminal. This process holds the master side and plays the Rokubi
  (:class:`jaxslide_runtime.drivers.rokubi.FakeRokubi`): it answers the configuration commands
  and writes one real 37-byte frame per control period with the plant's sensor reading (offset
  and noise included, float32 on the wire). The runtime opens the slave side with its pyserial
  driver.
- **Wheels**: the runtime's DAC transfers go to a UNIX datagram socket (``--wheels socket:``);
  this process decodes them (:func:`~jaxslide_runtime.drivers.qolo_wheels.decode_transfers`)
  into millivolts and then (v, ω), the command the plant's wheel servos follow after the
  simulator's command latency (``SimConfig.latency_steps`` periods, the bus and drive delays
  the runtime does not have here).
- **Nominal command**: the simulator's planner (the linear DS to the attractor, from the
  plant's true pose) sent each period as operator datagrams over UDP (``--nominal udp:``).
- **Clock**: in ``lockstep`` mode this process owns time: it sends one tick per period on a
  UNIX stream socket (``--clock lockstep:``) and waits for the runtime's cycle-done reply, so a
  run is deterministic (tests). In ``realtime`` mode both run on their own monotonic clocks at
  200 Hz and the jitter is real.

The run starts with a pre-roll (:data:`PREROLL`): the plant held at its start, the robot at
rest, while the runtime configures the sensor and calibrates its offset (about 1 s); then the
scenario runs from rest (the simulator's scenarios start already driving, which the robot
cannot). Faults are injected at ``--fault-at`` seconds into the scenario (:data:`FAULTS`). The
outputs in DIR: ``hil.json`` (the summary below, and the JAX simulation of the same scenario
beside it; the plant, its time per control period ``plant_period_ms`` (median, p99, max [ms])
and ``loop_compilations``, the JAX compilations in the loop, which the warm-up holds at 0),
``trace.npz`` (per period: time, pose, velocity, pedestrian force, nominal, the decoded wheel
command, the plant's time ``plant_seconds``) and the runtime's own log ``runtime.jsonl``.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import json
import math
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jaxslide_runtime import bundle as rt_bundle
from jaxslide_runtime.drivers import qolo_wheels, rokubi
from jaxslide_runtime.nominal import OperatorFlag, send_operator

from jaxslide import stages
from jaxslide.model.scenarios import (BEHAVIOURS, PEDESTRIAN_TYPES, build_scenarios,
                                      with_pedestrian_model)
from jaxslide.simulate import SimConfig, SimParams, planner_view, simulate

MODES = ("lockstep", "realtime")
#: The HIL plants (``--plant``) and the simulator backend of the JAX reference run of each.
PLANTS = ("planar", "mujoco")
REFERENCE_BACKEND = {"planar": "planar", "mujoco": "mjx"}
#: Faults the harness injects: the sensor goes silent, sends NaN, flips 1 % of the bits of
#: every frame, sends a burst of garbage, resets (its timestamp restarts); the loop overruns
#: (lockstep: the clock jumps by :data:`OVERRUN_PERIODS`; realtime: the runtime is stopped for
#: as long with SIGSTOP); the operator's e-stop; SIGTERM to the runtime; SIGKILL to its loop.
FAULTS = ("none", "silent", "nan", "bitflip", "garbage", "reset", "overrun", "estop", "sigterm",
          "sigkill")
#: Wall time [s] the lockstep clock waits after sending SIGTERM (``fault = "sigterm"``) before
#: its next tick, for the runtime's supervisor to forward it to the loop.
LOCKSTEP_SIGNAL_WAIT_S = 0.2
#: Seconds of the plant held at rest before the scenario starts (sensor configuration and the
#: runtime's ~1 s offset calibration).
PREROLL = 1.6
#: Bit error rate of the "bitflip" fault.
BIT_ERROR_RATE = 0.01
#: Length of the "garbage" burst [s].
GARBAGE_SECONDS = 0.1
#: Periods the "overrun" fault stalls the runtime.
OVERRUN_PERIODS = 5
#: The robot counts as stopped below this speed [m/s] (the freeze threshold of SPEC §7).
STOPPED_SPEED = 0.05
#: Waiting for the runtime process (start-up, a cycle) [s].
START_TIMEOUT = 60.0
CYCLE_TIMEOUT = 10.0

_TICK = struct.Struct("<QdII")
_DONE = struct.Struct("<Q")


@dataclasses.dataclass(frozen=True)
class HilScenario:
    """One Experiment-A-like collision: the robot drives at ``speed`` toward a pedestrian met
    at ``angle`` on the bumper (SPEC §9).

    speed [m/s];  angle: γ at the contact [rad];  behaviour, pedestrian: names
    horizon: the scenario's length after the pre-roll [s];  seed: noise, offset
    """

    speed: float = 1.0
    angle: float = math.pi / 6
    behaviour: str = "static"
    pedestrian: str = "adult"
    horizon: float = 8.0
    seed: int = 0

    def __post_init__(self):
        if not 0.05 <= self.speed <= 1.5:
            raise ValueError(f"--speed {self.speed}: expected 0.05 to 1.5 m/s")
        if not -math.pi / 2 <= self.angle <= math.pi / 2:
            raise ValueError(f"--angle {self.angle}: expected -π/2 to π/2 rad")
        if self.behaviour not in BEHAVIOURS:
            raise ValueError(f"--behaviour {self.behaviour!r}: expected one of {list(BEHAVIOURS)}")
        if self.pedestrian not in PEDESTRIAN_TYPES:
            raise ValueError(f"--pedestrian {self.pedestrian!r}: expected one of "
                             f"{list(PEDESTRIAN_TYPES)}")
        if not 0.5 <= self.horizon <= 120:
            raise ValueError(f"--horizon {self.horizon}: expected 0.5 to 120 s")

    def scenarios(self):
        rng = np.random.default_rng(self.seed)
        return build_scenarios(
            speed=np.array([self.speed]), angle=np.array([self.angle]),
            behaviour=np.array([BEHAVIOURS.index(self.behaviour)]),
            ped_types=np.array([[PEDESTRIAN_TYPES.index(self.pedestrian)]]),
            walk_velocity=np.array([[-0.5, 0.0]]), jitter=np.zeros((1, 1)),
            friction=np.array([0.3]), offset=rng.normal(size=(1, 6)),
            keys=rng.integers(0, 2**32, (1, 2), dtype=np.uint32), approach_time=1.5)


def sim_params(bundle: rt_bundle.Bundle) -> tuple[SimParams, str]:
    """The simulator's parameters and estimator name for a bundle's controller: the HIL plant
    and the JAX reference run. The runtime's ``ideal`` reads the sensor as it is, which in the
    simulator is the ``raw`` estimator."""
    from jaxslide.control import sliding_ds as jsds
    from jaxslide.geometry import BumperGeometry

    p = bundle.params
    controller = jsds.ControllerParams(
        sliding=jsds.SlidingDSGains(**dataclasses.asdict(p.sliding)),
        admittance=jsds.AdmittanceGains(**dataclasses.asdict(p.admittance)),
        limits=jsds.RobotLimits(**dataclasses.asdict(p.limits)),
        geometry=BumperGeometry(**dataclasses.asdict(p.geometry)), kind=p.kind,
        speed_bound=p.speed_bound, hysteresis=p.hysteresis, time_step=p.time_step)
    params = SimParams(controller=controller)
    if bundle.estimator == "lstm":
        from jaxslide.estimation.lstm import from_arrays
        return dataclasses.replace(params, estimator=from_arrays(bundle.lstm)), "lstm"
    return params, "raw"


#: The metrics (SPEC §7, :mod:`jaxslide.metrics`) reported for a HIL run and its JAX reference.
REPORTED = ("peak_force", "onset_time", "transient_time", "settled", "mean_force", "std_force",
            "force_error", "sliding_time", "time_above_transient", "progress", "frozen_time",
            "hull_contact_time", "peak_hull_force")


def trace_metrics(params: SimParams, scenario, trace: dict, horizon: float) -> dict:
    """The simulator's per-scenario metrics (SPEC §7) of a recorded HIL trace: the same
    accumulators ``simulate`` folds each control period, run over the trace (time, pose,
    velocity, ped_forces, on_arc), so a HIL run and the simulation are measured alike.
    ``scenario``: the one-scenario batch. Also ``passed``: the robot's axle ends ahead of the
    pedestrian's centre along the approach (+x)."""
    from jaxslide.metrics import finalize_metrics, init_metric_state, update_metric_state

    one = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), scenario)
    planner = stages.get_planner(SimConfig().planner)
    ctrl = params.controller
    dt = ctrl.time_step
    point = jax.vmap(planner.tracked_point, in_axes=(None, 0))(
        params.planner, jnp.asarray(trace["pose"], jnp.float32))
    m = init_metric_state(point[0], one.attractor, trace["ped_forces"].shape[1])

    def fold(m, x):
        t, forces, arc, speed, pt = x
        return update_metric_state(SimConfig().metrics, m, time=t, dt=dt,
                                   force_limit=ctrl.sliding.force_limit,
                                   activation_force=ctrl.sliding.activation_force,
                                   ped_forces=forces, on_arc=arc, speed=speed, point=pt,
                                   attractor=one.attractor), None

    xs = tuple(jnp.asarray(trace[k], jnp.float32) for k in ("time", "ped_forces", "on_arc"))
    m, _ = jax.lax.scan(fold, m, xs + (jnp.asarray(trace["velocity"][:, 0], jnp.float32), point))
    metrics = finalize_metrics(m, horizon=horizon, dt=dt, force_limit=ctrl.sliding.force_limit,
                               attractor=one.attractor)
    out = {k: float(getattr(metrics, k)) for k in REPORTED}
    out["passed"] = bool(trace["pose"][-1, 0] > trace["ped_position"][-1, 0])
    return out


def jax_reference(bundle: rt_bundle.Bundle, scenario: HilScenario,
                  backend: str = "planar") -> dict:
    """The JAX simulation of the same scenario and controller on the simulator ``backend``
    (:data:`REFERENCE_BACKEND` of the HIL plant), measured like the HIL run. On ``mjx`` the
    physics sub-steps are rolled (``remat``, which changes no value of a forward run but float
    rounding): XLA then compiles MJX's step once instead of ``substeps`` times, 40 % less
    compilation (21 s instead of 36 s on the 2-core CPU)."""
    params, estimator = sim_params(bundle)
    scenarios = scenario.scenarios()
    result = simulate(params, scenarios, SimConfig(horizon=scenario.horizon, estimator=estimator,
                                                   backend=backend, record=True,
                                                   remat=backend == "mjx"))
    tr = jax.tree_util.tree_map(lambda x: np.asarray(x[0], np.float64), result.trajectory)
    out = {k: float(np.asarray(getattr(result.metrics, k))[0]) for k in REPORTED}
    out["passed"] = bool(tr.pose[-1, 0] > tr.ped_position[-1, 0, 0])
    return out


@functools.partial(jax.jit, static_argnames=("config",))
def _look(params: SimParams, one, state, noise, config: SimConfig):
    """The observation and the planner's command of one scenario ``one`` (no batch axis)."""
    obs = stages.get_backend(config.backend).observe(params.plant, one, state, noise)
    nominal = stages.get_planner(config.planner).command(
        params.planner, obs.pose, obs.time, planner_view(one, obs.ped_position, obs.ped_velocity))
    return (obs.wrench, nominal, obs.ped_force, obs.on_arc, obs.pose, obs.velocity,
            obs.ped_position[0])


@functools.partial(jax.jit, static_argnames=("config",))
def _advance(params: SimParams, one, state, command, config: SimConfig):
    """One control period of the plant under the wheel command (v, ω) (2,)."""
    backend = stages.get_backend(config.backend)
    dt = params.controller.time_step / config.substeps

    def sub(s, _):
        return backend.step(params.plant, one, s, command, dt), None

    return jax.lax.scan(sub, state, None, length=config.substeps)[0]


@functools.partial(jax.jit, static_argnames=("planner",))
def _plan(planner_params, one, pose, time, ped_position, ped_velocity, planner: str):
    """The planner's nominal command (v, ω) (2,) of one scenario ``one`` (no batch axis) from
    the plant's pose (3,), time () [s] and pedestrians (P, 2): what :func:`_look` computes,
    for a plant observed outside JAX (:class:`_MujocoPlant`)."""
    return stages.get_planner(planner).command(
        planner_params, pose, time, planner_view(one, ped_position, ped_velocity))


class _Plant:
    """The planar plant of one scenario, stepped one control period at a time: ``look(noise)``
    the observation and the planner's command (the tuple of :func:`_look`, ``noise`` (6,)
    standard-normal draws of the sensor's), ``advance(command)`` one control period of
    ``config.substeps`` sub-steps under the wheel command (v, ω) (2,) [m/s, rad/s]. The jitted
    functions take the parameters and the scenario as arguments, so every run of a process
    (every test) reuses one compilation."""

    def __init__(self, params: SimParams, scenario: HilScenario, config: SimConfig):
        self.scenario = scenario.scenarios()
        one = with_pedestrian_model(params.plant.pedestrian,
                                    jax.tree_util.tree_map(lambda x: x[0], self.scenario))
        # Only the stage names and the sub-steps matter to the plant: one static key.
        key = SimConfig(backend=config.backend, planner=config.planner,
                        substeps=config.substeps)
        self._look = functools.partial(_look, params, one, config=key)
        self._advance = functools.partial(_advance, params, one, config=key)
        state = stages.get_backend(config.backend).init(params.plant, one)
        # From rest: the robot cannot start already driving as the simulator's scenarios do.
        self.state = state.replace(velocity=jnp.zeros_like(state.velocity))
        self.noise_key = one.key
        # Compiled now, before the runtime starts: a compilation inside the real-time loop
        # would stall the sensor stream (and trip the runtime's watchdog). With the
        # arguments' types of the loop, twice: the first output state may carry other weak
        # types than the initial one.
        start = self.state
        for _ in range(2):
            jax.block_until_ready(self.look(np.zeros(6, np.float32)))
            self.advance(np.zeros(2))
        self.state = start

    def look(self, noise):
        return self._look(self.state, noise)

    def advance(self, command) -> None:
        self.state = jax.block_until_ready(self._advance(self.state,
                                                         jnp.asarray(command, jnp.float32)))


class _MujocoPlant:
    """MuJoCo's C engine as the plant (:class:`jaxslide.model.mujoco_c.MujocoPlant`, the MJX
    backend's model at the physics step ``time_step / config.substeps``), with the interface of
    :class:`_Plant`: ``look(noise)`` is ``MujocoPlant.observe`` and the planner's command
    (:func:`_plan`), ``advance(command)`` is ``config.substeps`` calls of ``MujocoPlant.step``.

    From rest, as the planar plant: the MJX backend's initial state drives the base at the
    nominal speed; here the base's velocities (``qvel[:3]``) and the wheel servos' integrals are
    zero (the mount starts at rest, the pedestrians as the scenario says)."""

    def __init__(self, params: SimParams, scenario: HilScenario, config: SimConfig):
        from jaxslide.model.mujoco_c import MujocoPlant

        self.scenario = scenario.scenarios()
        # As generated: MujocoPlant applies the plant's pedestrian table itself.
        one = jax.tree_util.tree_map(lambda x: x[0], self.scenario)
        self.substeps = config.substeps
        self.engine = MujocoPlant(params.plant, one, params.controller.time_step / config.substeps)
        self.engine.data.qvel[:3] = 0.0
        self.engine.servo_integral = np.zeros(2)
        self._plan = functools.partial(_plan, params.planner, one, planner=config.planner)
        self.noise_key = one.key
        # Compiled now (see _Plant), on the loop's argument types, from a copy of the state
        # that is put back afterwards: the warm-up steps are not part of the run.
        engine = self.engine
        saved = (copy.copy(engine.data), engine.sensor.copy(), engine.servo_integral.copy())
        for _ in range(2):
            jax.block_until_ready(self.look(np.zeros(6, np.float32)))
            self.advance(np.zeros(2))
        engine.data, engine.sensor, engine.servo_integral = saved

    def look(self, noise):
        obs = self.engine.observe(noise)
        nominal = self._plan(obs.pose, obs.time, obs.ped_position, obs.ped_velocity)
        return (obs.wrench, nominal, obs.ped_force, obs.on_arc, obs.pose, obs.velocity,
                obs.ped_position[0])

    def advance(self, command) -> None:
        command = np.asarray(command, np.float64)
        for _ in range(self.substeps):
            self.engine.step(command)


def _make_plant(plant: str, params: SimParams, scenario: HilScenario, config: SimConfig):
    """The HIL plant named ``plant`` (:data:`PLANTS`), warmed up."""
    return (_MujocoPlant if plant == "mujoco" else _Plant)(params, scenario, config)


class _CompileCounter:
    """Counts JAX's tracing and compilation events (``/jax/core/compile/...``) while active:
    the HIL loop holds it at zero (a compilation in the loop stalls the sensor stream)."""

    def __init__(self):
        self.count = 0

    def _listen(self, event: str, duration: float, **_) -> None:
        if event.startswith("/jax/core/compile/"):
            self.count += 1

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self._listen)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_duration_listener(self._listen)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


class Harness:
    """One HIL run (see the module docstring). ``run()`` returns the summary dict."""

    def __init__(self, bundle_arg: str, scenario: HilScenario, out: Path, mode: str = "lockstep",
                 fault: str = "none", fault_at: float = 3.0, latency_steps: int = 3,
                 runtime_python: str = sys.executable, plant: str = "planar"):
        if mode not in MODES:
            raise ValueError(f"--mode {mode!r}: expected one of {list(MODES)}")
        if plant not in PLANTS:
            raise ValueError(f"--plant {plant!r}: expected one of {list(PLANTS)}")
        if fault not in FAULTS:
            raise ValueError(f"--fault {fault!r}: expected one of {list(FAULTS)}")
        if not 0.0 <= fault_at <= scenario.horizon:
            raise ValueError(f"--fault-at {fault_at}: expected 0 to the horizon "
                             f"({scenario.horizon} s)")
        self.bundle_arg = bundle_arg
        self.bundle = (rt_bundle.paper_bundle() if bundle_arg == "paper"
                       else rt_bundle.load_bundle(bundle_arg))
        self.scenario, self.out, self.mode = scenario, Path(out), mode
        self.fault, self.fault_at, self.latency_steps = fault, fault_at, latency_steps
        self.python = runtime_python
        self.plant = plant
        self.period = self.bundle.params.time_step

    # -- the runtime process ------------------------------------------------------------------

    def _start_runtime(self, tmp: Path, slave_path: str, port: int):
        cmd = [self.python, "-m", "jaxslide_runtime", "run", "--bundle", self.bundle_arg,
               "--sensor", slave_path, "--wheels", f"socket:{tmp / 'dac.sock'}",
               "--nominal", f"udp:127.0.0.1:{port}", "--log", str(self.out / "runtime.jsonl"),
               "--activate"]
        if self.mode == "lockstep":
            cmd += ["--clock", f"lockstep:{tmp / 'clock.sock'}"]
        self.stderr_path = self.out / "runtime.stderr"
        with open(self.stderr_path, "wb") as stderr:
            return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                    stderr=stderr)

    # -- one run --------------------------------------------------------------------------------

    def run(self) -> dict:
        self.out.mkdir(parents=True, exist_ok=True)
        params, estimator = sim_params(self.bundle)
        config = SimConfig(horizon=self.scenario.horizon, estimator=estimator,
                           latency_steps=self.latency_steps)
        plant = _make_plant(self.plant, params, self.scenario, config)
        # The sensor noise of every period, drawn before the runtime starts: drawing it (a
        # compilation) once the runtime's clock has connected could outlast the runtime's
        # 1 s wait for the sensor's acknowledgement.
        preroll = int(round(PREROLL / self.period))
        periods = preroll + int(round(self.scenario.horizon / self.period))
        noise_keys = jax.random.split(plant.noise_key, periods + 1)
        noise = np.asarray(jax.vmap(lambda key: jax.random.normal(key, (6,)))(noise_keys),
                           np.float32)
        rng = np.random.default_rng(self.scenario.seed + 1)
        with tempfile.TemporaryDirectory(prefix="jaxslide-hil-") as tmp:
            tmp = Path(tmp)
            master, slave, slave_path = rokubi.open_pty()
            fake = rokubi.FakeRokubi(master)
            dac = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            dac.bind(str(tmp / "dac.sock"))
            dac.setblocking(False)
            port = _free_udp_port()
            operator = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            listener = None
            if self.mode == "lockstep":
                listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                listener.bind(str(tmp / "clock.sock"))
                listener.listen(1)
                listener.setblocking(False)
            proc = self._start_runtime(tmp, slave_path, port)
            try:
                trace, events = self._loop(plant, noise, fake, dac, operator, port, listener,
                                           proc, rng)
            finally:
                try:
                    proc.wait(10 if self.mode == "lockstep" else 0.0)
                except subprocess.TimeoutExpired:
                    pass
                if proc.poll() is None:
                    proc.send_signal(signal.SIGTERM)
                    try:
                        proc.wait(10)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.wait()
                for s in (dac, operator, listener):
                    if s is not None:
                        s.close()
                os.close(master)
                os.close(slave)
        return self._report(trace, events, proc.returncode)

    def _loop(self, plant, noise, fake, dac, operator, port, listener, proc, rng):
        period = self.period
        lockstep = self.mode == "lockstep"
        conn = None
        start = time.monotonic()
        if lockstep:
            # The runtime configures the sensor, then connects its clock.
            while conn is None:
                fake.service(0.005)
                try:
                    conn, _ = listener.accept()
                except BlockingIOError:
                    pass
                if proc.poll() is not None:
                    raise RuntimeError(f"the runtime exited with {proc.returncode} before its "
                                       f"clock connected: {self.stderr_path.read_text()[-2000:]}")
                if time.monotonic() - start > START_TIMEOUT:
                    raise RuntimeError("the runtime did not connect its lockstep clock")
            conn.settimeout(CYCLE_TIMEOUT)
        preroll = int(round(PREROLL / period))
        steps = int(round(self.scenario.horizon / period))
        fault_step = preroll + int(round(self.fault_at / period))
        mv = qolo_wheels.DISABLED
        queue = [np.zeros(2)] * self.latency_steps
        records = {k: [] for k in ("time", "pose", "velocity", "ped_forces", "on_arc",
                                   "ped_position", "nominal", "command", "applied",
                                   "plant_seconds")}
        events = {"fault_step": fault_step, "fault_time": (fault_step - preroll) * period,
                  "runtime_alive_at_end": True}
        timestamp = 1_000_000
        garbage_until = -1
        seq = 0
        k = 0
        next_deadline = time.monotonic()
        # Nothing may compile in the loop (the plants are warmed up): counted, and reported.
        with _CompileCounter() as compiles:
            while k < preroll + steps:
                held = k < preroll
                started = time.perf_counter()
                looked = [np.asarray(x, np.float64) for x in plant.look(noise[k])]
                wrench, nominal, ped_forces, on_arc, pose, velocity, ped_xy = looked
                looked = time.perf_counter() - started
                if held:
                    nominal = np.zeros(2)
                flags = 0
                faulting = k >= fault_step and self.fault != "none"
                if faulting and self.fault == "estop":
                    flags |= int(OperatorFlag.ESTOP)
                send_operator(operator, ("127.0.0.1", port), seq, float(nominal[0]),
                              float(nominal[1]), flags)
                # The sensor.
                fake.service(0.0)
                sent = 0
                if faulting and self.fault == "reset" and k == fault_step:
                    fake.reboot()
                    sent += len(rokubi.BOOT_TEXT)
                    timestamp = 0
                if faulting and self.fault == "garbage" and k == fault_step:
                    garbage_until = k + int(round(GARBAGE_SECONDS / period))
                if fake.mode == "run" and not (faulting and self.fault == "silent"):
                    if k < garbage_until:
                        junk = rng.integers(0, 256, rokubi.FRAME_SIZE, dtype=np.uint8).tobytes()
                        fake.send(junk)
                        sent += len(junk)
                    else:
                        nan = faulting and self.fault == "nan"
                        values = np.full(6, np.nan) if nan else wrench
                        frame = rokubi.encode_frame(values, timestamp % 2**32)
                        if faulting and self.fault == "bitflip":
                            bits = np.unpackbits(np.frombuffer(frame, np.uint8))
                            bits ^= (rng.random(bits.size) < BIT_ERROR_RATE).astype(np.uint8)
                            frame = np.packbits(bits).tobytes()
                        fake.send(frame)
                        sent += len(frame)
                timestamp += int(round(period * 1e6))
                # Signals and overruns.
                if faulting and k == fault_step:
                    self._signal_fault(proc)
                overrun = faulting and self.fault == "overrun" and k == fault_step
                jump = OVERRUN_PERIODS if overrun else 0
                # One cycle of the runtime.
                alive = True
                if lockstep:
                    seq += 1 + jump
                    try:
                        conn.sendall(_TICK.pack(seq, seq * period, sent, 0))
                        alive = self._await_cycle(conn, fake, proc)
                    except OSError:
                        alive = False
                else:
                    seq += 1
                    next_deadline += period * (1 + jump)
                    time.sleep(max(0.0, next_deadline - time.monotonic()))
                if (not alive or proc.poll() is not None) and events["runtime_alive_at_end"]:
                    events.update(runtime_alive_at_end=False, runtime_gone_step=k)
                    try:
                        proc.wait(CYCLE_TIMEOUT)  # the supervisor's last transfers are sent
                    except subprocess.TimeoutExpired:
                        pass
                mv = self._drain_dac(dac, mv)
                command = np.array(qolo_wheels.body_velocity_from_millivolts(mv))
                queue.append(command)
                applied = queue.pop(0)
                started = time.perf_counter()
                for _ in range(1 + jump):
                    if not held:
                        plant.advance(applied)
                # The plant's time of one control period: observation, planner, sub-steps.
                plant_seconds = looked + (time.perf_counter() - started) / (1 + jump)
                for name, value in (("time", (k - preroll) * period), ("pose", pose),
                                    ("velocity", velocity), ("ped_forces", ped_forces),
                                    ("on_arc", on_arc),
                                    ("ped_position", ped_xy), ("nominal", nominal),
                                    ("command", command), ("applied", applied),
                                    ("plant_seconds", plant_seconds)):
                    records[name].append(np.asarray(value, np.float64))
                k += 1 + jump
                if not events["runtime_alive_at_end"] and k > events["runtime_gone_step"] + 200:
                    break
        if conn is not None:
            conn.close()  # the runtime sees the clock end and shuts down cleanly
        events["loop_compilations"] = compiles.count
        trace = {name: np.stack(v) for name, v in records.items()}
        return trace, events

    @staticmethod
    def _await_cycle(conn, fake, proc) -> bool:
        """Wait for the runtime's cycle-done reply, answering the sensor's configuration
        commands meanwhile (the runtime configures the sensor after its clock connects, and
        may reconfigure it later); False if the runtime went away."""
        reply = b""
        deadline = time.monotonic() + CYCLE_TIMEOUT
        while len(reply) < _DONE.size:
            ready, _, _ = select.select([conn], [], [], 0.002)
            if ready:
                chunk = conn.recv(_DONE.size - len(reply))
                if not chunk:
                    return False
                reply += chunk
            else:
                fake.service(0.0)
                if proc.poll() is not None or time.monotonic() > deadline:
                    return False
        return True

    def _signal_fault(self, proc) -> None:
        if self.fault == "sigterm":
            proc.send_signal(signal.SIGTERM)
            if self.mode == "lockstep":
                # The supervisor forwards the signal to its loop; in lockstep the next clock
                # tick would otherwise race that forwarding (on a loaded machine the loop ran
                # two more periods first), so the clock waits as a real 5 ms period would
                # not need to.
                time.sleep(LOCKSTEP_SIGNAL_WAIT_S)
        elif self.fault == "sigkill":
            children = _children(proc.pid)
            os.kill(children[0] if children else proc.pid, signal.SIGKILL)
        elif self.fault == "overrun" and self.mode == "realtime":
            proc.send_signal(signal.SIGSTOP)
            time.sleep(OVERRUN_PERIODS * self.period)
            proc.send_signal(signal.SIGCONT)

    @staticmethod
    def _drain_dac(dac, mv):
        transfers = []
        while True:
            try:
                transfers.append(dac.recv(64))
            except (BlockingIOError, InterruptedError):
                break
        if transfers:
            mv = qolo_wheels.decode_transfers(transfers, previous=mv)
        return mv

    def _report(self, trace, events, returncode) -> dict:
        from jaxslide_runtime.log import read_log

        scenario_part = trace["time"] >= 0
        t = trace["time"][scenario_part]
        params, _ = sim_params(self.bundle)
        summary = trace_metrics(params, self.scenario.scenarios(),
                                {k: v[scenario_part] for k, v in trace.items()},
                                self.scenario.horizon)
        # The plant's time per control period in the scenario (the pre-roll holds it) [ms]:
        # the real-time budget is the period, with the runtime's cycle beside it.
        stepped = trace["plant_seconds"][scenario_part] * 1e3
        out = {"bundle": self.bundle_arg, "bundle_sha256": self.bundle.sha256,
               "scenario": dataclasses.asdict(self.scenario), "mode": self.mode,
               "plant": self.plant, "fault": self.fault, "fault_at": self.fault_at,
               "runtime_exit_code": returncode, "hil": summary,
               "plant_period_ms": {"median": float(np.median(stepped)),
                                   "p99": float(np.percentile(stepped, 99)),
                                   "max": float(np.max(stepped))}, **events}
        if self.fault != "none":
            after = t >= events["fault_time"]
            command = trace["command"][scenario_part][after]
            speed = np.abs(trace["velocity"][scenario_part][after, 0])
            zero = np.flatnonzero(np.all(command == 0.0, axis=1))
            still = np.flatnonzero(speed < STOPPED_SPEED)
            out["periods_to_zero_command"] = int(zero[0]) if zero.size else None
            out["periods_to_stopped"] = int(still[0]) if still.size else None
            out["command_zero_to_end"] = bool(zero.size and np.all(
                np.all(command[zero[0]:] == 0.0, axis=1)))
        log = read_log(self.out / "runtime.jsonl")
        out["log_cycles"] = len(log.cycles)
        out["log_skipped_lines"] = log.skipped
        out["log_events"] = [{k: e.get(k) for k in ("event", "name", "t", "k", "reason", "fault")
                              if k in e} for e in log.events]
        np.savez(self.out / "trace.npz", **trace)
        (self.out / "hil.json").write_text(json.dumps(out, indent=1, default=str) + "\n")
        return out


def run_hil(bundle: str, scenario: HilScenario, out, mode="lockstep", fault="none",
            fault_at=3.0, compare=True, plant="planar") -> dict:
    """A HIL run on ``plant`` (:data:`PLANTS`) and, with ``compare``, the JAX simulation of the
    same scenario on the same model (:data:`REFERENCE_BACKEND`) beside it: ``summary["jax"]``,
    its backend ``summary["jax_backend"]`` and ``summary["differences"]`` (HIL minus JAX)."""
    harness = Harness(bundle, scenario, Path(out), mode=mode, fault=fault, fault_at=fault_at,
                      plant=plant)
    summary = harness.run()
    if compare:
        summary["jax_backend"] = REFERENCE_BACKEND[plant]
        summary["jax"] = jax_reference(harness.bundle, scenario, REFERENCE_BACKEND[plant])
        hil, ref = summary["hil"], summary["jax"]
        summary["differences"] = {k: hil[k] - ref[k] for k in
                                  ("peak_force", "onset_time", "transient_time", "mean_force",
                                   "std_force", "progress")
                                  if k in hil and k in ref}
        (Path(out) / "hil.json").write_text(json.dumps(summary, indent=1, default=str) + "\n")
    return summary
