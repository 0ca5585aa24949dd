"""The 200 Hz control loop on Qolo: lifecycle, absolute-deadline scheduling, faults, log.

Lifecycle (ros2_control style; each transition returns a :class:`TransitionResult`, never
raises, and is logged as an event)::

    UNCONFIGURED --configure (sensor.open)--> INACTIVE --activate (offset calibration)--> ACTIVE
    ACTIVE --deactivate (controlled stop)--> INACTIVE;  any --shutdown--> FINALIZED
    any --fault--> ERROR (latched) --reset--> INACTIVE   (then ACTIVE only through activate)

Outside ACTIVE (and outside a controlled stop) the wheel output is held disabled (zero on every
channel, re-asserted every period). The sensor is read every period in every configured state,
so its buffer never backs up and its faults are seen.

Each cycle runs at the absolute deadline t_k = t_0 + k·T of the injected clock: read the
sensor (its newest valid frame), read the nominal source (and the operator's flags), step the
runtime (or, with no fresh frame, the watchdog logic), write the wheels, log the cycle. A cycle
that starts more than :data:`OVERRUN_TOLERANCE` after its deadline is an overrun; deadlines
that passed meanwhile are skipped (counted, not caught up), so the loop never runs a burst of
back-to-back cycles on old data.

Faults and their reactions (each reaction is logged, as a ``fault`` event, before it is taken)
===========================================================================================

==========================  ==================================================================
fault                       reaction
==========================  ==================================================================
(a) watchdog: no fresh      The previous command is held for the first 2 missed periods (a
valid frame for 3 periods   single late frame is normal serial jitter); at the 3rd: controlled
(``loop.WATCHDOG``)         stop starts in that same period, ERROR latched.
(b) runtime step fault      That step's safe command (the runtime decelerates toward 0 within
(NaN, absurd, stale input;  the acceleration limits); 3 consecutive faulty steps: controlled
``runtime.*``)              stop, ERROR latched (``loop.RUNTIME_FAULT``).
(c) sensor fault flagged    SENSOR_RESET, STATUS, LINK: controlled stop, ERROR latched
by the driver               (``loop.SENSOR_FAULT``). CRC, RESYNC, BAD_VALUE, TIMESTAMP_GAP:
                            counted and logged, the bad frame is not used (if frames stop
                            coming, the watchdog acts).
(d) overrun                 A cycle starting > 0.5 ms late: counted and logged
                            (``loop.OVERRUN``). More than 2 periods late while ACTIVE: the data
                            is stale, controlled stop, ERROR latched (``loop.LATE``).
(e) e-stop (operator's      Zero command at once, outputs disabled, ERROR latched
ESTOP flag, SIGUSR1,        (``loop.ESTOP``). Only an explicit reset (RESET flag,
``estop()``)                ``reset()``) leaves ERROR, to INACTIVE; ACTIVE again only through
                            activate (ACTIVATE flag, ``--activate``).
(f) SIGINT / SIGTERM        Zero command at once, outputs disabled, log flushed, sensor closed,
                            FINALIZED; the command exits 130 / 143 with one line on stderr.
(g) the loop process        ``jaxslide-runtime run`` runs the loop under a supervisor process
killed or crashed           that holds the same wheel output: it writes zero and disables the
                            outputs at once and appends a ``supervisor`` event to the log.
(h) supervisor process      Controlled stop, ERROR latched (``loop.SUPERVISOR_LOST``): the
gone (``supervisor_pid``)   loop no longer has its guard against its own death.
(i) wheel output failed     Outputs disabled (best effort: the DAC may hold a mix of old and
(its ``fault`` value, e.g.  new channels), ERROR latched (``loop.WHEEL_OUTPUT``).
SPI, or it raised)
==========================  ==================================================================

What "controlled stop" means, with numbers. The stop is ``runtime.stop_step()`` each period:
the wheel *command* ramps to zero at Qolo's acceleration limits (2 m/s², 7.35 rad/s², i.e.
0.01 m/s and 0.037 rad/s per 5 ms period). It starts in the period the fault is detected
(≤ 3 periods after the last valid frame for the watchdog), but zero *speed* takes
max(|v|/0.01, |ω|/0.037) periods: from 1.5 m/s, 150 periods (0.75 s, 0.56 m travelled); from
the contact speed bound ξ_max = 0.5 m/s, 50 periods (0.25 s, 6 cm); from 1.18 rad/s, 33
periods. "Zero within 3 more periods" therefore holds only from |v| ≤ 0.03 m/s and |ω| ≤
0.11 rad/s; the loop computes the bound at the fault, logs it, and if the ramp has not reached
zero :data:`STOP_MARGIN_PERIODS` after it, writes zero and disables (``loop.STOP_TIMEOUT``).
Once the command is zero the outputs are disabled.

Why a ramp rather than zero at once on a sensor fault: commanding zero hands the stop to the
drive's own speed controller, which brakes at a rate the loop neither knows nor bounds; from
1.5 m/s a 0.2 s stop is 7.5 m/s² (0.76 g), enough to throw Qolo's standing rider forward. A
lost force signal does not make the motion itself dangerous within a fraction of a second, the
ramp at the rated deceleration is the stop the rider was designed for, and it adds at most
6 cm of travel from contact speed. This is a category-1 stop (IEC 60204-1: controlled, then
power removed). The e-stop and the termination signals are category 0 (zero at once): a person
(or the operating system) decided to stop now, and the drive brakes.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import signal
import sys
import time
from typing import Any, NamedTuple

import numpy as np

from jaxslide_runtime import qolo
from jaxslide_runtime.interfaces import SensorFault, SensorRead
from jaxslide_runtime.sliding_ds import RobotLimits, safe_command

#: Consecutive periods without a fresh valid frame that trip the watchdog (SPEC §10: a frame
#: older than 3 periods is missing).
WATCHDOG_PERIODS = 3
#: Consecutive faulty runtime steps that are treated as the watchdog.
PERSISTENT_FAULT_PERIODS = 3
#: A cycle starting later than this after its deadline is an overrun [s] (10 % of the period).
OVERRUN_TOLERANCE = 0.5e-3
#: A cycle later than this many periods acts on stale data: controlled stop and ERROR.
LATE_LIMIT_PERIODS = 2.0
#: Periods granted beyond the computed ramp length before the stop is forced to zero.
STOP_MARGIN_PERIODS = 3
#: Offset calibration: collect this much time of valid frames [s] (the issue: ~1 s) ...
CALIBRATION_TIME = 1.0
#: ... within at most this much time [s], or the activation is refused.
CALIBRATION_TIMEOUT = 2.0

#: Sensor faults that stop the robot and latch ERROR (the others only make a frame unusable).
SERIOUS_SENSOR_FAULTS = SensorFault.SENSOR_RESET | SensorFault.STATUS | SensorFault.LINK

#: The operator source's flags (``nominal.UdpOperator.flags``), by value.
FLAG_ESTOP, FLAG_RESET, FLAG_ACTIVATE = 1, 2, 4

#: Exit codes of :meth:`ControlLoop.run` (signals: 128 + the signal number).
EXIT_OK = 0  # ended (duration, harness ended) with no fault latched
EXIT_ERROR = 3  # ended with ERROR latched
EXIT_NOT_STARTED = 4  # configuration failed


class LifecycleState(enum.Enum):
    UNCONFIGURED = "UNCONFIGURED"
    INACTIVE = "INACTIVE"
    ACTIVE = "ACTIVE"
    ERROR = "ERROR"
    FINALIZED = "FINALIZED"


class TransitionResult(NamedTuple):
    """ok: the transition happened; state: the state after it; reason: why not (or a note)."""

    ok: bool
    state: LifecycleState
    reason: str


class RunResult(NamedTuple):
    """exit_code (EXIT_* or 128 + signal); reason in words; the final state; counters."""

    exit_code: int
    reason: str
    state: LifecycleState
    cycles: int
    overruns: int


def _flag_names(flags: Any, prefix: str) -> list[str]:
    """Names of the single-bit members set in an IntFlag value, e.g. ['sensor.CRC']."""
    value = int(flags)
    if not value:
        return []
    members = getattr(type(flags), "__members__", {})
    names = [f"{prefix}.{name}" for name, m in members.items()
             if int(m) and not int(m) & (int(m) - 1) and value & int(m)]
    return names or [f"{prefix}.0x{value:x}"]


def stop_periods(command, limits: RobotLimits, period: float) -> int:
    """Periods a ramp at the acceleration limits needs from ``command`` (v, ω) to zero."""
    v, w = abs(float(command[0])), abs(float(command[1]))
    dv, dw = limits.max_acceleration * period, limits.max_angular_acceleration * period
    # 1e-9: an exact multiple of the step must not round up to one more period.
    return math.ceil(max(v / dv if dv > 0 else 0.0, w / dw if dw > 0 else 0.0) - 1e-9)


class ControlLoop:
    """The loop: owns time and the lifecycle; the devices and the runtime are injected.

    runtime: ``jaxslide_runtime.runtime.Runtime``-like (``step``, ``stop_step``, ``calibrate``,
        ``reset``, ``command``; ``bundle`` if present supplies the period, limits and header)
    sensor: ForceSensor;  wheels: WheelOutput;  nominal: NominalSource (``flags`` if present:
        the operator's ESTOP / RESET / ACTIVATE bits)
    clock: Clock (``clock.LoopClock`` extras used when present)
    log: ``log.LogWriter``-like (``header``, ``cycle``, ``event``, ``flush``)
    odometry: ``update(v, w, dt)`` and ``pose`` (3,), the pose given to the nominal source
        (dead reckoning on the commanded velocity); None: the pose stays (0, 0, 0)
    period: T [s]; default the bundle's 1 / loop_rate, else Qolo's 5 ms
    limits: RobotLimits for the stop bound; default the bundle's, else Qolo's
    supervisor_pid: the supervisor's pid; the loop stops if its parent changes
    timer: measures each cycle's work for the log (not used for scheduling)
    """

    def __init__(self, runtime, sensor, wheels, nominal, clock, log, odometry=None,
                 period: float | None = None, limits: RobotLimits | None = None,
                 supervisor_pid: int | None = None, header: dict | None = None,
                 timer=time.perf_counter):
        bundle = getattr(runtime, "bundle", None)
        if period is None:
            period = (1.0 / bundle.loop_rate if bundle is not None else qolo.CONTROL_PERIOD)
        if not (math.isfinite(period) and period > 0.0):
            raise ValueError(f"period = {period!r} must be a positive number of seconds")
        if limits is None:
            limits = bundle.params.limits if bundle is not None else RobotLimits()
        self.runtime, self.sensor, self.wheels, self.nominal = runtime, sensor, wheels, nominal
        self.clock, self.log, self.odometry = clock, log, odometry
        self.period, self.limits, self.timer = float(period), limits, timer
        self.supervisor_pid = supervisor_pid
        self.state = LifecycleState.UNCONFIGURED

        # Schedule: t_k = t0 + k·T, anchored when cycling starts.
        self._t0: float | None = None
        self._k = 0
        self._depth = 0  # > 0 while a public method is running cycles
        self.cycle = 0  # cycles run
        self.overruns = 0
        self.skipped = 0
        self.counts: dict[str, int] = {}  # per fault name, every occurrence
        self._prev_time: float | None = None

        self._last_sample = None
        self._last_sensor_time: float | None = None
        self._missed = 0
        self._runtime_faults = 0
        self._stopping = False
        self._stop_target = LifecycleState.ERROR
        self._stop_count = 0
        self._stop_bound = 0
        self._estop_latched = False
        self._estop_request = False
        self._signal: int | None = None
        self._prev_flags = 0
        self._activate_requested = False
        self._calibration: list | None = None
        self._command = np.zeros(2)
        self._saved_handlers: dict = {}
        self._last_read_error: str | None = None
        self._write_header(header or {})

    # -----------------------------------------------------------------------------------------
    # Logging helpers
    # -----------------------------------------------------------------------------------------

    def _now(self) -> float | None:
        try:
            t = self.clock.now()
        except Exception:  # a broken clock must not stop a transition from being logged
            return None
        return t if math.isfinite(t) else None

    def _write_header(self, extra: dict) -> None:
        bundle = getattr(self.runtime, "bundle", None)
        fields: dict[str, Any] = {"period": self.period, "pid": os.getpid(),
                                  "limits": _as_dict(self.limits),
                                  "versions": _versions()}
        if bundle is not None:
            params = bundle.params
            fields.update(bundle_sha256=getattr(bundle, "sha256", None),
                          estimator=getattr(bundle, "estimator", None),
                          gains=_as_dict(params.sliding), kind=params.kind,
                          hysteresis=params.hysteresis)
        fields.update(extra)
        fields.setdefault("started", _utc_now())
        self.log.header(**fields)

    def _event(self, event: str, **fields) -> None:
        self.log.event(event, t=self._now(), k=self.cycle, **fields)

    def _count(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1

    def _transition(self, to: LifecycleState, ok: bool = True, reason: str = "") -> TransitionResult:
        before = self.state
        if ok:
            self.state = to
        self._event("transition", **{"from": before.value, "to": to.value, "ok": ok,
                                     "reason": reason})
        return TransitionResult(ok, self.state, reason)

    # -----------------------------------------------------------------------------------------
    # Outputs (never raise)
    # -----------------------------------------------------------------------------------------

    def _disable(self) -> None:
        try:
            self.wheels.disable()
        except Exception as error:  # the interface says never; a broken driver must not stop us
            self._count("loop.WHEEL_OUTPUT")
            self._event("fault", fault="loop.WHEEL_OUTPUT", reaction="none possible",
                        detail=f"disable raised {error!r}")

    def _zero_now(self) -> None:
        """Category-0 stop: zero command, outputs disabled."""
        self._command = np.zeros(2)
        self._stopping = False
        try:
            self.wheels.write(0.0, 0.0)
        except Exception:
            pass
        self._disable()

    # -----------------------------------------------------------------------------------------
    # Signals
    # -----------------------------------------------------------------------------------------

    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM request a shutdown, SIGUSR1 an e-stop; the handlers only set flags
        (checked at the start of every cycle) and wake the clock. Main thread only."""
        for signum, handler in ((signal.SIGINT, self._on_terminate),
                                (signal.SIGTERM, self._on_terminate),
                                (signal.SIGUSR1, self._on_estop_signal)):
            self._saved_handlers[signum] = signal.signal(signum, handler)

    def restore_signal_handlers(self) -> None:
        for signum, handler in self._saved_handlers.items():
            signal.signal(signum, handler)
        self._saved_handlers.clear()

    def _wake(self) -> None:
        interrupt = getattr(self.clock, "interrupt", None)
        if interrupt is not None:
            interrupt()

    def _on_terminate(self, signum, frame) -> None:
        if self._signal is None:
            self._signal = signum
        self._wake()

    def _on_estop_signal(self, signum, frame) -> None:
        self._estop_request = True
        self._wake()

    def estop(self) -> None:
        """Request an e-stop (acted on at the start of the next cycle)."""
        self._estop_request = True

    def request_shutdown(self, signum: int = signal.SIGTERM) -> None:
        """What SIGTERM does, for code that handles signals itself."""
        self._on_terminate(signum, None)

    # -----------------------------------------------------------------------------------------
    # Lifecycle transitions
    # -----------------------------------------------------------------------------------------

    def configure(self) -> TransitionResult:
        """UNCONFIGURED → INACTIVE: open the sensor (outputs disabled first)."""
        if self.state is not LifecycleState.UNCONFIGURED:
            return self._transition(LifecycleState.INACTIVE, False,
                                    f"configure needs UNCONFIGURED, the loop is {self.state.value}")
        self._disable()
        try:
            self.sensor.open()
        except Exception as error:
            return self._transition(LifecycleState.INACTIVE, False,
                                    f"sensor.open() failed: {type(error).__name__}: {error}")
        return self._transition(LifecycleState.INACTIVE)

    def activate(self) -> TransitionResult:
        """INACTIVE → ACTIVE: about 1 s of valid frames with the wheels at zero, the offset
        calibration (refused if the bumper is touched), then the runtime reset to rest."""
        if self.state is not LifecycleState.INACTIVE:
            return self._transition(LifecycleState.ACTIVE, False,
                                    f"activate needs INACTIVE, the loop is {self.state.value}")
        if self._estop_asserted():
            return self._transition(LifecycleState.ACTIVE, False, "the e-stop is asserted")
        needed = max(1, round(CALIBRATION_TIME / self.period))
        limit = math.ceil(CALIBRATION_TIMEOUT / self.period)
        self._calibration = []
        self._depth += 1
        try:
            for _ in range(limit):
                outcome = self._cycle()
                if outcome is not None:
                    return self._transition(LifecycleState.ACTIVE, False,
                                            f"calibration interrupted: {outcome}")
                if self.state is not LifecycleState.INACTIVE:
                    return self._transition(LifecycleState.ACTIVE, False,
                                            "a fault during calibration latched ERROR")
                if len(self._calibration) >= needed:
                    break
            samples = np.array(self._calibration, dtype=np.float64).reshape(-1, 6)
        finally:
            self._depth -= 1
            self._calibration = None
        if len(samples) < needed:
            reason = (f"only {len(samples)} of {needed} valid frames in "
                      f"{CALIBRATION_TIMEOUT:g} s")
            self._event("calibration", ok=False, offset=None, reason=reason,
                        samples=len(samples))
            return self._transition(LifecycleState.ACTIVE, False, f"calibration refused: {reason}")
        try:
            result = self.runtime.calibrate(samples)
        except Exception as error:
            result = None
            reason = f"runtime.calibrate raised {type(error).__name__}: {error}"
        else:
            reason = result.reason
        ok = result is not None and bool(result.ok)
        self._event("calibration", ok=ok,
                    offset=None if result is None else np.asarray(result.offset).tolist(),
                    reason=reason, samples=len(samples))
        if not ok:
            return self._transition(LifecycleState.ACTIVE, False, f"calibration refused: {reason}")
        self.runtime.reset((0.0, 0.0))
        self._command = np.zeros(2)
        self._missed = 0
        self._runtime_faults = 0
        return self._transition(LifecycleState.ACTIVE, True, reason)

    def deactivate(self) -> TransitionResult:
        """ACTIVE → INACTIVE: a controlled stop (ramp to zero), then outputs disabled."""
        if self.state is not LifecycleState.ACTIVE:
            return self._transition(LifecycleState.INACTIVE, False,
                                    f"deactivate needs ACTIVE, the loop is {self.state.value}")
        self._begin_stop(LifecycleState.INACTIVE, self._command)
        self._depth += 1
        try:
            while self._stopping and self.state is LifecycleState.ACTIVE:
                outcome = self._cycle()
                if outcome is not None:
                    self._zero_now()
                    return self._transition(LifecycleState.INACTIVE, True,
                                            f"interrupted ({outcome}): zeroed at once")
        finally:
            self._depth -= 1
        if self.state is not LifecycleState.ACTIVE:
            return TransitionResult(self.state is LifecycleState.INACTIVE, self.state,
                                    "a fault during the stop latched ERROR"
                                    if self.state is LifecycleState.ERROR else "")
        return self._transition(LifecycleState.INACTIVE)

    def reset(self) -> TransitionResult:
        """ERROR → INACTIVE, once the controlled stop has finished and no e-stop is asserted."""
        if self.state is not LifecycleState.ERROR:
            return self._transition(LifecycleState.INACTIVE, False,
                                    f"reset needs ERROR, the loop is {self.state.value}")
        if self._stopping:
            return self._transition(LifecycleState.INACTIVE, False,
                                    "the controlled stop is still running")
        if int(getattr(self.nominal, "flags", 0)) & FLAG_ESTOP:
            return self._transition(LifecycleState.INACTIVE, False,
                                    "the operator's e-stop is still asserted")
        self._estop_latched = self._estop_request = False
        self._missed = self._runtime_faults = 0
        self._zero_now()
        return self._transition(LifecycleState.INACTIVE)

    def shutdown(self, reason: str = "") -> TransitionResult:
        """Any state → FINALIZED: zero at once, outputs disabled, sensor closed, log flushed."""
        if self.state is LifecycleState.FINALIZED:
            return TransitionResult(False, self.state, "already FINALIZED")
        self._zero_now()
        try:
            self.sensor.close()
        except Exception as error:
            reason = f"{reason}; sensor.close raised {error!r}".strip("; ")
        self._event("shutdown", reason=reason, cycles=self.cycle, overruns=self.overruns,
                    skipped=self.skipped, counts=dict(self.counts))
        result = self._transition(LifecycleState.FINALIZED, True, reason)
        self.log.flush()
        return result

    def _estop_asserted(self) -> bool:
        return self._estop_request or bool(int(getattr(self.nominal, "flags", 0)) & FLAG_ESTOP)

    # -----------------------------------------------------------------------------------------
    # Fault reactions
    # -----------------------------------------------------------------------------------------

    def _begin_stop(self, target: LifecycleState, command) -> None:
        self._stopping = True
        self._stop_target = target
        self._stop_count = 0
        self._stop_bound = stop_periods(command, self.limits, self.period)

    def _trip(self, fault: str, detail: str, cycle_faults: list) -> None:
        """Controlled stop and ERROR latched; the fault event is written first."""
        cycle_faults.append(fault)
        self._count(fault)
        if self.state is LifecycleState.ACTIVE or self._stopping:
            bound = stop_periods(self._command, self.limits, self.period)
            self._event("fault", fault=fault, detail=detail,
                        reaction=f"controlled stop from v={self._command[0]:.3f} m/s, "
                                 f"ω={self._command[1]:.3f} rad/s: {bound} periods to zero "
                                 "at the acceleration limits, then outputs disabled; ERROR "
                                 "latched")
            self._begin_stop(LifecycleState.ERROR, self._command)
        else:
            self._event("fault", fault=fault, detail=detail,
                        reaction="outputs already disabled; ERROR latched")
        self._transition(LifecycleState.ERROR, True, fault)

    def _do_estop(self, source: str, cycle_faults: list) -> None:
        cycle_faults.append("loop.ESTOP")
        self._count("loop.ESTOP")
        self._event("fault", fault="loop.ESTOP", detail=source,
                    reaction="zero command at once, outputs disabled, ERROR latched")
        self._zero_now()
        self._estop_latched = True
        if self.state is not LifecycleState.ERROR:
            self._transition(LifecycleState.ERROR, True, "loop.ESTOP")

    # -----------------------------------------------------------------------------------------
    # One cycle
    # -----------------------------------------------------------------------------------------

    def _pending_exit(self) -> str | None:
        if self._signal is not None:
            return signal.Signals(self._signal).name
        if getattr(self.clock, "ended", False):
            return "the clock ended (the harness closed the lockstep socket)"
        return None

    def _read_sensor(self, now: float) -> SensorRead:
        take = getattr(self.clock, "take_sensor_bytes", None)
        expect = take() if take is not None else 0
        try:
            if expect:
                return self.sensor.read(now, expect_bytes=expect)
            return self.sensor.read(now)
        except Exception as error:  # the interface says never; treat it as a dead link
            self._last_read_error = f"sensor.read raised {type(error).__name__}: {error}"
            return SensorRead(None, SensorFault.LINK, 0, 0)

    def spin_once(self) -> str | None:
        """Run one period (wait for its deadline, read, decide, write, log): for tests and for
        callers that drive the loop themselves. Returns None, or why the loop must exit."""
        return self._cycle()

    def _cycle(self) -> str | None:
        """Wait for the next deadline and run one period. Returns None, or why the loop must
        exit now (a termination signal, the clock ended) before anything was done."""
        period = self.period
        if self._t0 is None:
            self._t0, self._k = self.clock.now(), 0
        deadline = self._t0 + self._k * period
        self.clock.sleep_until(deadline)
        exit_reason = self._pending_exit()
        if exit_reason is not None:
            return exit_reason
        now = self.clock.now()
        seq = getattr(self.clock, "seq", self.cycle)
        start = self.timer()
        faults: list[str] = []
        late = now - deadline
        if late > OVERRUN_TOLERANCE:
            self.overruns += 1
            self._count("loop.OVERRUN")
            faults.append("loop.OVERRUN")
        if late >= period:
            skipped = int(late // period)
            self.skipped += skipped
            self._k += skipped

        # Inputs.
        self._last_read_error = None
        read = self._read_sensor(now)
        sample = read.sample
        fresh = sample is not None and (self._last_sensor_time is None
                                        or sample.sensor_time > self._last_sensor_time)
        if fresh:
            self._last_sample, self._last_sensor_time = sample, sample.sensor_time
        for name in _flag_names(read.faults, "sensor"):
            self._count(name)
            faults.append(name)
        age = None if self._last_sample is None else now - self._last_sample.received
        pose = (np.asarray(self.odometry.pose, dtype=np.float64) if self.odometry is not None
                else np.zeros(3))
        try:
            nominal = np.asarray(self.nominal.command(now, pose), dtype=np.float64).reshape(2)
        except Exception:
            nominal = np.zeros(2)
            faults.append("loop.NOMINAL")
            self._count("loop.NOMINAL")
        # ``flags_seen`` (UdpOperator): every flag of the datagrams read this period, so an
        # ESTOP or RESET followed within the period by a datagram without it is not missed.
        level = int(getattr(self.nominal, "flags", 0))
        flags = level | int(getattr(self.nominal, "flags_seen", 0))
        rising = flags & ~self._prev_flags
        self._prev_flags = level

        # Decide.
        step = None
        active_control = False
        if (flags & FLAG_ESTOP or self._estop_request) and not self._estop_latched:
            self._do_estop("the operator's ESTOP flag" if flags & FLAG_ESTOP
                           else "SIGUSR1 / estop()", faults)
        elif not self._estop_latched:
            serious = SensorFault(int(read.faults)) & SERIOUS_SENSOR_FAULTS
            ppid_lost = (self.supervisor_pid is not None and os.getppid() != self.supervisor_pid)
            if self.state is LifecycleState.ACTIVE and not self._stopping:
                if serious:
                    self._trip("loop.SENSOR_FAULT", self._last_read_error or
                               ",".join(_flag_names(serious, "sensor")), faults)
                elif late > LATE_LIMIT_PERIODS * period:
                    self._trip("loop.LATE", f"cycle started {late * 1e3:.1f} ms late "
                               f"(> {LATE_LIMIT_PERIODS:g} periods): stale data", faults)
                elif ppid_lost:
                    self._trip("loop.SUPERVISOR_LOST", "the supervisor process is gone", faults)
                elif fresh:
                    self._missed = 0
                    step = self._runtime_step(sample, nominal, faults)
                    self._command = np.array([step.linear, step.angular], dtype=np.float64)
                    active_control = True
                    if step.faults:
                        self._runtime_faults += 1
                        if self._runtime_faults >= PERSISTENT_FAULT_PERIODS:
                            # This step's safe command is the first of the stop ramp.
                            self._trip("loop.RUNTIME_FAULT", f"{self._runtime_faults} "
                                       "consecutive faulty steps", faults)
                            self._stop_count = 1
                    else:
                        self._runtime_faults = 0
                else:
                    self._missed += 1
                    if self._missed >= WATCHDOG_PERIODS:
                        self._trip("loop.WATCHDOG", f"no valid frame for {self._missed} periods",
                                   faults)
                    else:
                        active_control = True  # hold the previous command
            elif self.state in (LifecycleState.INACTIVE, LifecycleState.ACTIVE):
                # INACTIVE (or calibrating), or deactivating: no motion is being controlled.
                if serious:
                    self._trip("loop.SENSOR_FAULT", self._last_read_error or
                               ",".join(_flag_names(serious, "sensor")), faults)
                elif ppid_lost:
                    self._trip("loop.SUPERVISOR_LOST", "the supervisor process is gone", faults)
                elif self._calibration is not None and fresh:
                    self._calibration.append(np.asarray(sample.wrench, dtype=np.float64))

        # The controlled stop (a trip this cycle, or one under way, or a deactivation).
        mode = "control" if active_control else ("calibrate" if self._calibration is not None
                                                 else "idle")
        stop_done = False
        if self._stopping:
            mode = "stop"
            if not active_control:  # else the runtime's safe command this cycle began the ramp
                self._command = self._stop_step()
                self._stop_count += 1
            if not np.any(self._command):
                stop_done = True
                self._event("stopped", periods=self._stop_count, bound=self._stop_bound,
                            to=self._stop_target.value)
            elif self._stop_count > self._stop_bound + STOP_MARGIN_PERIODS:
                faults.append("loop.STOP_TIMEOUT")
                self._count("loop.STOP_TIMEOUT")
                self._event("fault", fault="loop.STOP_TIMEOUT",
                            detail=f"not at zero after {self._stop_count} periods "
                                   f"(bound {self._stop_bound})",
                            reaction="zero command at once, outputs disabled")
                self._command = np.zeros(2)
                stop_done = True

        # Write: a command while controlling or stopping, else the outputs held disabled.
        if mode in ("control", "stop"):
            try:
                self.wheels.write(float(self._command[0]), float(self._command[1]))
                wheel_fault = getattr(self.wheels, "fault", 0)  # QoloWheels: a value
                if int(wheel_fault):
                    raise OSError(", ".join(_flag_names(wheel_fault, "wheels")))
            except Exception as error:
                faults.append("loop.WHEEL_OUTPUT")
                self._count("loop.WHEEL_OUTPUT")
                self._event("fault", fault="loop.WHEEL_OUTPUT", detail=repr(error),
                            reaction="outputs disabled (best effort), ERROR latched")
                self._command = np.zeros(2)
                stop_done = self._stopping
                self._disable()
                if self.state is not LifecycleState.ERROR:
                    self._transition(LifecycleState.ERROR, True, "loop.WHEEL_OUTPUT")
            if stop_done:
                self._stopping = False
                self._disable()
        else:
            self._command = np.zeros(2)
            self._disable()
        duration = self.timer() - start

        # Odometry on the commanded velocity over the elapsed time.
        if self.odometry is not None:
            dt = period if self._prev_time is None else now - self._prev_time
            self.odometry.update(float(self._command[0]), float(self._command[1]), dt)
        self._prev_time = now

        self.log.cycle({
            "t": now, "k": self.cycle, "state": self.state.value, "mode": mode,
            "wrench": np.asarray(sample.wrench).tolist() if fresh else None,
            "nominal": nominal.tolist(), "age": age,
            "estimate": None if step is None else np.asarray(step.estimate).tolist(),
            "force": None if step is None else float(step.contact_force),
            "angle": None if step is None else float(step.contact_angle),
            "active": False if step is None else bool(step.active),
            "command": self._command.tolist(), "late": late, "duration": duration,
            "overruns": self.overruns, "faults": faults,
        })
        cycle_done = getattr(self.clock, "cycle_done", None)
        if cycle_done is not None:
            cycle_done(seq)
        self.cycle += 1
        self._k += 1

        # Operator edges, acted on between cycles.
        if rising & FLAG_RESET and self.state is LifecycleState.ERROR:
            self.reset()
        if rising & FLAG_ACTIVATE:
            self._activate_requested = True
        return None

    def _runtime_step(self, sample, nominal, faults: list):
        try:
            step = self.runtime.step(np.asarray(sample.wrench, dtype=np.float64), nominal,
                                     sample.received)
        except Exception as error:  # the runtime says never; be the last line anyway
            command = safe_command(self._command, self.limits, self.period)
            step = _FallbackStep(float(command[0]), float(command[1]), 1, False, 0.0, 0.0,
                                 np.zeros(3))
            faults.append("loop.RUNTIME_EXCEPTION")
            self._count("loop.RUNTIME_EXCEPTION")
            self._last_read_error = repr(error)
            return step
        for name in _flag_names(step.faults, "runtime"):
            self._count(name)
            faults.append(name)
        return step

    def _stop_step(self) -> np.ndarray:
        try:
            step = self.runtime.stop_step()
            command = np.array([step.linear, step.angular], dtype=np.float64)
            if not np.all(np.isfinite(command)):
                raise ValueError(f"non-finite stop command {command}")
        except Exception:
            command = safe_command(self._command, self.limits, self.period)
        return command

    # -----------------------------------------------------------------------------------------
    # Running
    # -----------------------------------------------------------------------------------------

    def run(self, duration: float | None = None, activate: bool = False) -> RunResult:
        """Configure (if needed), optionally activate, and cycle until ``duration`` [s] of loop
        time has passed, a termination signal arrives or the clock ends; then shut down.

        At the end of ``duration`` an ACTIVE loop is deactivated (controlled stop) before the
        shutdown; a signal or the end of the clock zeroes at once.
        """
        if self.state is LifecycleState.UNCONFIGURED:
            result = self.configure()
            if not result.ok:
                self.shutdown(result.reason)
                return RunResult(EXIT_NOT_STARTED, result.reason, self.state, self.cycle,
                                 self.overruns)
        self._t0 = None  # anchor the schedule at the first cycle
        start = self.clock.now()
        if activate:
            self.activate()
        reason = "duration elapsed"
        while True:
            exit_reason = self._pending_exit()
            if exit_reason is not None:
                reason = exit_reason
                break
            if duration is not None and self.clock.now() - start >= duration - 1e-9:
                break
            outcome = self._cycle()
            if outcome is not None:
                reason = outcome
                break
            if self._activate_requested:
                self._activate_requested = False
                self.activate()
        if self._signal is not None:
            self._count("loop.SIGNAL")
            self._event("fault", fault="loop.SIGNAL", detail=reason,
                        reaction="zero command at once, outputs disabled, log flushed, "
                                 "FINALIZED")
            self._zero_now()
            final = self.state
            self.shutdown(reason)
            return RunResult(128 + self._signal, reason, final, self.cycle, self.overruns)
        if self.state is LifecycleState.ACTIVE and not getattr(self.clock, "ended", False):
            self.deactivate()
        final = self.state
        self.shutdown(reason)
        if self._signal is not None:  # it came during the final controlled stop
            return RunResult(128 + self._signal, signal.Signals(self._signal).name, final,
                             self.cycle, self.overruns)
        code = EXIT_ERROR if final is LifecycleState.ERROR else EXIT_OK
        return RunResult(code, reason, final, self.cycle, self.overruns)


class _FallbackStep(NamedTuple):
    linear: float
    angular: float
    faults: int
    active: bool
    contact_force: float
    contact_angle: float
    estimate: np.ndarray


def _as_dict(obj) -> dict | None:
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    return dict(vars(obj)) if hasattr(obj, "__dict__") else None


def _versions() -> dict:
    versions = {"python": sys.version.split()[0], "numpy": np.__version__}
    try:
        from importlib.metadata import PackageNotFoundError, version
        try:
            versions["jaxslide_runtime"] = version("jaxslide-runtime")
        except PackageNotFoundError:
            versions["jaxslide_runtime"] = "not installed (source tree)"
    except ImportError:
        pass
    return versions


def _utc_now() -> str:
    import datetime
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
