"""One runtime step on the robot: raw F/T sample and nominal command in, wheel command out.

``Runtime(bundle).step(raw_wrench, nominal, now)`` runs, every 5 ms:

    sensor offset removal → estimator (the LSTM over the last 6 samples, or the sensor's own
    F_x, F_y, M_z) → contact estimation (γ, F_c; SPEC §2) → the controller (SPEC §4) →
    Qolo's limits

with the same arithmetic as the simulator's exact mode (``jaxslide.simulate`` with
``record=True`` replays to 1e-9 through this class: ``tests/deploy/test_replay_parity.py``).

What it adds for the robot: explicit state, and a safe answer to every input. A step never
raises, never returns a non-finite value and never a command outside the bundle's limits. Each
refusal is a :class:`RuntimeFault` flag on the returned :class:`WheelCommand`, and the command
is then the *safe command*, a deceleration toward (0, 0) within the acceleration limits
(:func:`jaxslide_runtime.sliding_ds.safe_command`); the estimator's window and the controller's
latches are left as they were, so one bad sample does not poison the next six:

| flag | input | reaction |
|---|---|---|
| BAD_SHAPE | wrench not 6 numbers, nominal not 2, now not a number | safe command |
| NONFINITE_INPUT | NaN or ±inf anywhere in the wrench, the nominal or now | safe command |
| ABSURD_INPUT | a finite value beyond :data:`ABSURD_FORCE` / :data:`ABSURD_MOMENT` / :data:`ABSURD_NOMINAL_SPEED` / :data:`ABSURD_NOMINAL_TURN_RATE` | safe command |
| STALE_INPUT | ``now`` not later than the previous accepted sample's | safe command |
| NOT_CALIBRATED | no offset yet (:meth:`Runtime.calibrate` not run or refused) | safe command |
| CONTROLLER | the law overflowed on a finite input | safe command |

What the loop does when faults persist (the watchdog, the e-stop) is :mod:`jaxslide_runtime.loop`'s.

Units: SI; wrenches in sensor frame S (SPEC §1), commands (v [m/s], ω [rad/s]).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from typing import NamedTuple

import numpy as np

from jaxslide_runtime import lstm, sliding_ds
from jaxslide_runtime.bundle import Bundle

#: A sensor reading beyond these is not a contact but a broken sensor or a corrupted value
#: [N], [N·m]: ten times the Rokubi's measuring range and far above any force the robot can
#: exert on a person.
ABSURD_FORCE = 5000.0
ABSURD_MOMENT = 500.0
#: A nominal command beyond these is not a command but garbage [m/s], [rad/s] (Qolo's limits
#: are 1.5 m/s and 1.18 rad/s; a nominal within these is clamped by the limits as usual).
ABSURD_NOMINAL_SPEED = 10.0
ABSURD_NOMINAL_TURN_RATE = 20.0

#: Offset calibration (at activation, wheels at rest, nobody touching the bumper): at least this
#: many samples (0.5 s at 200 Hz; the loop collects about 1 s).
MIN_CALIBRATION_SAMPLES = 100
#: Refused if the horizontal force or M_z varies more than this over the window (std) [N],
#: [N·m]: a person's touch varies by newtons, the Rokubi's noise is a fraction of a newton.
CALIBRATION_MAX_FORCE_STD = 2.0
CALIBRATION_MAX_MOMENT_STD = 0.5
#: ... or drifts by more than this between the window's halves [N] (a slow lean).
CALIBRATION_MAX_FORCE_DRIFT = 2.0
#: ... or if the mean horizontal force exceeds this [N]: the bumper shell's weight loads F_z and
#: the tilting moments, not F_x, F_y; a horizontal offset this large is a push (or a sensor
#: that needs service) and would be subtracted from every later contact.
CALIBRATION_MAX_HORIZONTAL_OFFSET = 30.0


class RuntimeFault(enum.IntFlag):
    """Why a step returned the safe command (several may be set); NONE when healthy."""

    NONE = 0
    BAD_SHAPE = enum.auto()
    NONFINITE_INPUT = enum.auto()
    ABSURD_INPUT = enum.auto()
    STALE_INPUT = enum.auto()
    NOT_CALIBRATED = enum.auto()
    CONTROLLER = enum.auto()


class WheelCommand(NamedTuple):
    """The output of one step.

    linear, angular: the command (v [m/s], ω [rad/s]), finite and inside the limits
    faults: RuntimeFault (NONE when the law ran)
    active: the controller acts on a contact (F_c > F_a, or the hysteresis latch)
    contact_force: F_c [N] (0 without a contact);  contact_angle: γ [rad]
    estimate: (3,) the estimated (F_xS, F_yS, M_zS) [N, N, N·m] (zeros on a fault)
    """

    linear: float
    angular: float
    faults: RuntimeFault
    active: bool
    contact_force: float
    contact_angle: float
    estimate: np.ndarray


class CalibrationResult(NamedTuple):
    """ok: the offset was accepted;  offset: (6,) the window's mean [N, N·m];  reason: why not."""

    ok: bool
    offset: np.ndarray
    reason: str


def _as_vector(value, size: int) -> np.ndarray | None:
    """``value`` as a float64 (size,) array, or None if it is not ``size`` real numbers."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        return None
    if a.shape != (size,):
        return None
    return a


class Runtime:
    """The controller of one bundle with its state (see the module docstring).

    offset: (6,) sensor offset removed from every sample [N, N·m] (None until calibrated)
    command: (2,) the last command issued [m/s, rad/s]
    """

    def __init__(self, bundle: Bundle):
        self.bundle = bundle
        self.params = bundle.params
        self.offset: np.ndarray | None = None
        self._lstm = (lstm.LSTMEstimator.from_arrays(bundle.lstm)
                      if bundle.estimator == "lstm" else None)
        self.reset()

    @property
    def command(self) -> np.ndarray:
        return self._state.command.copy()

    def reset(self, command=(0.0, 0.0)) -> None:
        """Controller and estimator state for a robot following ``command`` (2,): the latches
        cleared, the LSTM window emptied (zeros, as at power-up), no previous sample."""
        command = np.asarray(command, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(command)):
            command = np.zeros(2)
        lim = self.params.limits
        command = np.array([min(max(command[0], lim.min_speed), lim.max_speed),
                            min(max(command[1], -lim.max_turn_rate), lim.max_turn_rate)])
        self._state = sliding_ds.init_controller_state(command)
        self._last_time = -math.inf
        if self._lstm is not None:
            self._lstm.reset()

    def set_offset(self, offset) -> None:
        """Use ``offset`` (6,) [N, N·m] as the sensor offset (a known offset: replay, tests)."""
        offset = _as_vector(offset, 6)
        if offset is None or not np.all(np.isfinite(offset)):
            raise ValueError(f"offset must be 6 finite numbers, got {offset!r}")
        self.offset = offset

    def calibrate(self, samples) -> CalibrationResult:
        """The sensor offset from ``samples`` (K, 6) raw readings taken at rest, untouched.

        Accepted (and used from then on) unless: fewer than :data:`MIN_CALIBRATION_SAMPLES`, a
        non-finite value, or the bumper looks touched: the horizontal force's or M_z's spread,
        a drift between the halves of the window, or a large mean horizontal force (the limits
        above). A refusal keeps the previous offset."""
        try:
            samples = np.asarray(samples, dtype=np.float64)
        except (TypeError, ValueError):
            return CalibrationResult(False, np.zeros(6), "samples are not numbers")
        if samples.ndim != 2 or samples.shape[1] != 6:
            return CalibrationResult(False, np.zeros(6),
                                     f"expected (K, 6) samples, got shape {samples.shape}")
        k = samples.shape[0]
        if k < MIN_CALIBRATION_SAMPLES:
            return CalibrationResult(False, np.zeros(6), f"{k} samples, need at least "
                                     f"{MIN_CALIBRATION_SAMPLES}")
        if not np.all(np.isfinite(samples)):
            return CalibrationResult(False, np.zeros(6), "non-finite samples")
        mean = samples.mean(axis=0)
        force_std = float(np.max(samples[:, :2].std(axis=0)))
        moment_std = float(samples[:, 5].std())
        drift = float(np.max(np.abs(samples[: k // 2, :2].mean(0) - samples[k // 2:, :2].mean(0))))
        horizontal = float(math.hypot(mean[0], mean[1]))
        if force_std > CALIBRATION_MAX_FORCE_STD:
            reason = (f"the bumper is being touched: horizontal force std {force_std:.2f} N > "
                      f"{CALIBRATION_MAX_FORCE_STD} N")
        elif moment_std > CALIBRATION_MAX_MOMENT_STD:
            reason = (f"the bumper is being touched: M_z std {moment_std:.3f} N·m > "
                      f"{CALIBRATION_MAX_MOMENT_STD} N·m")
        elif drift > CALIBRATION_MAX_FORCE_DRIFT:
            reason = (f"the bumper is being touched: horizontal force drifted {drift:.2f} N > "
                      f"{CALIBRATION_MAX_FORCE_DRIFT} N over the window")
        elif horizontal > CALIBRATION_MAX_HORIZONTAL_OFFSET:
            reason = (f"mean horizontal force {horizontal:.1f} N > "
                      f"{CALIBRATION_MAX_HORIZONTAL_OFFSET} N: the bumper is being pushed (or "
                      f"the sensor needs service)")
        else:
            self.offset = mean
            return CalibrationResult(True, mean, "")
        return CalibrationResult(False, mean, reason)

    def _safe(self, faults: RuntimeFault) -> WheelCommand:
        command = sliding_ds.safe_command(self._state.command, self.params.limits,
                                          self.params.time_step)
        self._state = dataclasses.replace(self._state, command=command, fault=True)
        return WheelCommand(float(command[0]), float(command[1]), faults, False, 0.0, 0.0,
                            np.zeros(3))

    def stop_step(self) -> WheelCommand:
        """One step of a controlled stop: decelerate toward (0, 0) within the acceleration
        limits (the loop's watchdog and stop requests); faults NONE."""
        out = self._safe(RuntimeFault.NONE)
        self._state = dataclasses.replace(self._state, fault=False)
        return out

    def step(self, raw_wrench, nominal, now) -> WheelCommand:
        """One control step (see the module docstring).

        raw_wrench: (6,) newest sensor sample (F_x, F_y, F_z, M_x, M_y, M_z) in S, offset
            included [N, N·m];  nominal: (2,) planner command (v_u, ω_u) [m/s, rad/s]
        now: the sample's time on the loop clock [s]; must increase from step to step
        """
        wrench, nom = _as_vector(raw_wrench, 6), _as_vector(nominal, 2)
        try:
            now = float(now)
        except (TypeError, ValueError, OverflowError):
            now = None
        if wrench is None or nom is None or now is None:
            return self._safe(RuntimeFault.BAD_SHAPE)
        fx, fy, fz, mx, my, mz = wrench.tolist()
        v, w = nom.tolist()
        f, m, sv, sw = ABSURD_FORCE, ABSURD_MOMENT, ABSURD_NOMINAL_SPEED, ABSURD_NOMINAL_TURN_RATE
        # One comparison chain on floats (NaN fails every comparison, so only finite, sane
        # inputs pass); which check failed is worked out only on the way to the safe command.
        if not (-f <= fx <= f and -f <= fy <= f and -f <= fz <= f and -m <= mx <= m
                and -m <= my <= m and -m <= mz <= m and -sv <= v <= sv and -sw <= w <= sw
                and math.isfinite(now)):
            finite = all(map(math.isfinite, (fx, fy, fz, mx, my, mz, v, w, now)))
            return self._safe(RuntimeFault.ABSURD_INPUT if finite else RuntimeFault.NONFINITE_INPUT)
        if now <= self._last_time:
            return self._safe(RuntimeFault.STALE_INPUT)
        if self.offset is None:
            return self._safe(RuntimeFault.NOT_CALIBRATED)
        self._last_time = now
        calibrated = wrench - self.offset
        if self._lstm is not None:
            estimate = self._lstm.update(calibrated)
        else:
            estimate = calibrated[[0, 1, 5]]
        state, command = sliding_ds.controller_step(self.params, self._state, estimate, nom)
        if state.fault:
            self._state = state
            return WheelCommand(float(command[0]), float(command[1]), RuntimeFault.CONTROLLER,
                                False, 0.0, 0.0, np.zeros(3))
        self._state = state
        return WheelCommand(float(command[0]), float(command[1]), RuntimeFault.NONE,
                            _is_active(self.params, state), float(state.contact_force),
                            float(state.contact_angle), estimate)


def _is_active(params, state) -> bool:
    """Whether the controller acted on the contact this step (for the log): the freeze latch,
    never for ``none``, else the law's activation (F_c > F_a, or the hysteresis latch)."""
    if params.kind == "freeze":
        return bool(state.frozen)
    if params.kind == "none":
        return False
    return bool(state.active)
