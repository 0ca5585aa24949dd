"""The real bumper from the published estimator: fit the simulated sensor model so that the
paper's network, fed our readings of the calibration grid, recovers the applied wrench.

``jaxslide calibrate sensor --config configs/calibrate_sensor.toml --out DIR`` (issue 15, part 2).

The published LSTM (``qolo_bumper_lstm.tflite``, imported by
:mod:`jaxslide.estimation.tflite_import`) was trained on the real Qolo's bumper: it is a model
of the inverse of the real sensor. Feeding it the readings of our planar sensor model
(:func:`jaxslide.estimation.calibration.on_board_reading`: bypass, lag, cross-talk, lever-arm
moments, noise) of the paper's 9 × 4 grid procedure and asking it to return the applied wrench
(F_x, F_y, M_z) is a loss on the sensor parameters θ:

    L(θ) = mean over windows and components k of ((net(R_θ(window)) − applied)_k / σ_k)²

with σ = the paper's Table I RNN test std (9.99 N, 14.99 N, 0.82 N·m): the residuals are in
units of the error the network makes on the real bumper, so L ≈ 3 would be "as good as on the
real sensor". The network's input is what the published runtime feeds it (its
``bumper_prediction.py`` / ``prediction_model/nn.py``): the raw reading less the start-up
offset, in N and N·m, 6 samples oldest first, zeros before the first (our window is
:func:`jaxslide.estimation.lstm.predict` with the imported scales 1).

θ lives in a box of *physically plausible* values (:data:`PLAUSIBLE`, narrower than the
allowed :data:`jaxslide.ranges.SENSOR`; each with its reason) through the sin map of
:mod:`jaxslide.tune.gains` (θ = lo + (hi − lo)(1 + sin z) / 2), and is fitted by optax Adam
on z from several starts, ``jax.grad`` through the reading model and the network.

``contact_height`` is the shift of the whole shell (the grid's rows and the pedestrian's shin
contact) along z_R relative to the sensor origin: a grid row at nominal height h is read at
h + contact_height, and the simulator's shin contact sits at contact_height (the default 0:
the grid spans -0.05 … 0.10 m around the sensor, :mod:`jaxslide.estimation.calibration`).
The offset the runtime removes at start (``offset_scale``) is not identifiable here: the
calibration recordings and the robot both remove it, and the network expects zero at rest (its
output for a zero window is (0.15 N, 0.39 N, -0.03 N·m)); it is left at its value.

The real sensor's frame (a discrete part of the fit, :data:`FRAMES`). Candidates: the 8 proper
rotations R = Rz(k·90°)·Ry(180°)^f (the real sensor reads (R F_S, R M_S)) × the output as the
applied wrench or its reaction (σ = ±1); each is scored at the default sensor on the fit grid
(:func:`score_frames`), the best ``frame_fits`` are fitted continuously, the lowest loss wins.
Evidence from the published files (the probes: a constant 6-sample window of one channel;
the ν-SVRs' input statistics mu/sigma and their 29,976 support vectors, which are real
training inputs, raw Fx, Fy, Mx, My, Mz):

=================  ====================================================================
probe / data       what the published network / data shows
=================  ====================================================================
F_y = +10…+150 N   F_y out 4.7, 20, 45, 93, 141 (≈ input, saturates at 142): pushes are
                   +F_y in the network's axes as in S (y_real = +y_S)
F_y = −10…−250 N   F_y out 0.0 … 1.0: no response to a pull (its head is bounded)
F_x = ±10…±250 N   F_x out +0.4 … −13.6 … +57 (non-monotone, both signs alike): F_x alone
                   is not how it reads a lateral force
M_x = +0.5 N·m     F_y out 141 (−0.5: 7; −2: 141): tiny moments drive the output
M_y = +0.5…+10     F_y 66 … 142, M_z −0.3 … −8.5;  M_y < 0: F_y ≤ 56, M_z ≈ 0
M_z = +0.5…+10     M_z out −0.6 … −1.1;  M_z < 0: −0.3 … +0.16 (weak, sign reversed)
F_z = ±10…±250 N   F_y out 16 … 110 for either sign: the net reads F_z as a load
SVR mu / sigma     Fx −41 ± 60, Fy +75 ± 93 N, Mx −0.19 ± 0.44, My +0.40 ± 1.37,
                   Mz −0.15 ± 0.90 N·m: moments ~100× smaller than our grid's lever
                   arms and r_b f_t give (±0.05…0.10 m × 100 N, 0.33 m × f_t)
SVR support vecs   corr(Fx, Fy) = −0.91; force direction atan2(Fx, Fy) median −27.5°,
                   5–95 % [−44°, −2°]: the real pushes lie in one 40° sector off the y
                   axis, not the symmetric ±70° of our grid, nor a 90° multiple
=================  ====================================================================

So the force axes agree with S up to the sign of x (y_real = +y_S for pushes); M_z reads
reversed; no 90° rotation is supported (the pushes are along +y). The documented run ranks
Rz180/reaction (input x, y, M_x, M_y negated, output M_z negated) 46.5 at the default sensor,
Rz0·Ry180 57.7, Rz0 65.3 (S), and after the continuous fit 37.7, 39.1, 40.2: the frame is
chosen but not decisively, and every candidate stays above the loss of an estimate of zero
(30.8 on the held-out grid). No signed-permutation convention explains the network: its
inputs were a narrower sector of directions and ~100× smaller moments than any rigid
contact at our grid's heights gives, which is a difference of the data, not of the axes.

Identifiability: the Jacobian J of the residuals with respect to the *unit-scaled* parameters
u = (θ − lo) / (hi − lo) at the best fit (forward mode), its singular values and right
singular vectors, and the Laplace approximation cov(u) = s² (JᵀJ)⁻¹, s² = RSS / (N − p)
(residual variance). The residuals of one recording are strongly correlated in time, so the
Laplace std is a lower bound; the singular values say which directions the data pin down.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.config.calibration import PROFILES, CalibrationConfig
from jaxslide.config.read import as_float, load
from jaxslide.geometry import BumperGeometry, contact_wrench
from jaxslide.model.params import BumperSensor
from jaxslide.ranges import SENSOR
from jaxslide.validate import ConfigError, check_choices, check_number, check_unknown

#: The paper's Table I, RNN test: error (mean, std) per component (F_x [N], F_y [N], M_z [N·m]).
PAPER_RNN_TEST = {"F_x": (-0.16, 9.99), "F_y": (-4.36, 14.99), "M_z": (0.10, 0.82)}
AXES = ("F_x", "F_y", "M_z")
#: Residual scale σ per component: the paper's RNN test std [N, N, N·m].
RESIDUAL_SCALE = np.array([9.99, 14.99, 0.82], np.float32)
#: Repository root (the default tflite path is relative to it).
REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_TFLITE = "../shared/reference/qolo_bumper_lstm.tflite"
DEFAULT_SVR = "../shared/reference/qolo_bumper_svr"
#: Selection margin on the held-out loss [loss units]: 3 is the loss of the paper's own
#: Table I errors, so a frame must explain at least one "paper's error" more than S does.
FRAME_MARGIN = 3.0

#: Physically plausible range of each fitted sensor field, (lo, hi, reason). Sources: the
#: paper (§ "Non-linear compliance compensation": a 900 g ABS shell on a Botasys Rokubi 2.0 at
#: the centre of the semicircular bumper, mounted through padding and spring-loaded screws at
#: each side that release part of the load to the frame), the README's physical model
#: (r_b = 0.33 m, padding 4 N/mm) and SPEC §6.
PLAUSIBLE = {
    "contact_height": (-0.15, 0.15,
                       ("the shell is a band around the sensor: 0.9 kg of ~3 mm ABS "
                       "(1.04 g/cm³) over the half-circumference π·0.33 m = 1.04 m is "
                       "~0.28 m tall, so its rows lie within about ±0.14 m of the sensor")),
    "bypass_base": (0.0, 0.35,
                    ("padding and the side screws carry part of the load in parallel, but "
                    "the sensor must see most of a frontal push (the paper's estimator "
                    "recovers ~150 N pushes with ~10 N error)")),
    "bypass_side": (0.0, 0.35,
                    ("the screws sit at the sides: more bypass towards |γ| = π/2, at most "
                    "as much again as at the front (sum of fractions < 1, ranges.SENSOR)")),
    "bypass_stiffening": (0.0, 0.25,
                          ("the padding stiffens with force (foam: a few times its initial "
                          "stiffness at full compression), taking up to a quarter more")),
    "bypass_moment": (0.0, 0.5,
                      ("the moment about z_S is carried by the side screws' lever arm "
                      "(~r_b) more than the force: up to half extra off-centre")),
    "lag": (0.002, 0.05,
            ("shell 0.9 kg on 4 N/mm padding: √(k/m) = 67 rad/s, 1/ω = 15 ms; with the "
            "padding's damping the first-order delay lies between the sensor's own filter "
            "(~2 ms at its 400+ Hz rate) and 50 ms")),
    "crosstalk": (0.0, 0.10,
                  ("6-axis F/T sensors state cross-talk of a few % of full scale; a shell mount "
                  "tilted by up to 5° adds sin 5° ≈ 0.09 of the force to the other axes")),
}
#: Fields fitted by default.
DEFAULT_FITTED = tuple(PLAUSIBLE)
#: Margin inside [0, 1] for a start's unit value (arcsin is infinite at ±1).
START_MARGIN = 1e-3


# ---------------------------------------------------------------------------------------
# Config


@dataclasses.dataclass(frozen=True)
class SensorFitConfig:
    """Validated ``configs/calibrate_sensor.toml``.

    tflite: the published network's file (relative: to the repository root)
    fitted: the sensor fields fitted, a subset of :data:`PLAUSIBLE`
    bounds: (name, lo, hi) overrides of :data:`PLAUSIBLE`, each inside ranges.SENSOR
    fit_seed, heldout_seed: calibration seeds of the fitted grid and of the held-out grid
    duration: seconds per recording [s];  repetitions: recordings per grid point and profile
    profiles: force profiles (subset of calibration.PROFILES)
    stride: a window every ``stride`` samples (200 Hz) enters the loss
    starts: fits from this many starts (the first is the default sensor);  seed: their draws
    steps: Adam steps per start;  learning_rate: Adam's step on z
    lag_substeps: sub-steps of the sensor lag per 400 Hz sample
    sensor: base values of every BumperSensor field (the unfitted keep them)
    frames: candidate conventions of the real sensor against S (names of :data:`FRAMES`)
    frame_fits: the continuous fit runs on this many of them, the best scored at the
        default sensor first (the rest are pruned), and always on S (``"Rz0"``)
    frame_margin: the selection rule (:func:`select_frame`): S is kept unless a candidate's
        fitted held-out loss is below S's AND the zero-estimate loss by more than this
    grid: ``"full"`` the 9 × 4 grid of :mod:`jaxslide.estimation.calibration`; ``"svr"`` the
        sector-matched grid (:func:`svr_sector`): contact angles, row heights and tangential
        ratio from the published SVRs' support vectors (the real training inputs)
    svr: the SVR files' prefix (``PREFIX_{Fx,Fy,Tz}.npz``, relative: to the repository root)
    sector_angles, sector_heights: angles and rows of the sector-matched grid
    """

    tflite: str = DEFAULT_TFLITE
    fitted: tuple[str, ...] = DEFAULT_FITTED
    bounds: tuple[tuple[str, float, float], ...] = ()
    fit_seed: int = 0
    heldout_seed: int = 1
    duration: float = 4.0
    repetitions: int = 1
    profiles: tuple[str, ...] = PROFILES
    stride: int = 2
    starts: int = 4
    seed: int = 0
    steps: int = 150
    learning_rate: float = 0.05
    lag_substeps: int = 4
    sensor: BumperSensor = dataclasses.field(default_factory=BumperSensor)
    frames: tuple[str, ...] = ("Rz0",)
    frame_fits: int = 1
    frame_margin: float = FRAME_MARGIN
    grid: str = "full"
    svr: str = DEFAULT_SVR
    sector_angles: int = 5
    sector_heights: int = 3

    def box(self) -> dict[str, tuple[float, float]]:
        """name → (lo, hi) of each fitted field."""
        box = {n: PLAUSIBLE[n][:2] for n in self.fitted}
        for name, lo, hi in self.bounds:
            if name in box:
                box[name] = (lo, hi)
        return box

    def tflite_path(self) -> Path:
        """The network's file: ``tflite`` (relative: to the repository root); with the
        default value and ``$JAXSLIDE_REFERENCE`` set (the tests' convention, for a checkout
        whose ``../shared`` is elsewhere), that folder's file."""
        env = os.environ.get("JAXSLIDE_REFERENCE")
        if self.tflite == DEFAULT_TFLITE and env:
            return Path(env) / Path(DEFAULT_TFLITE).name
        p = Path(self.tflite)
        return p if p.is_absolute() else REPO_ROOT / p

    def svr_prefix(self) -> Path:
        """The SVR files' prefix, resolved as :meth:`tflite_path`."""
        env = os.environ.get("JAXSLIDE_REFERENCE")
        if self.svr == DEFAULT_SVR and env:
            return Path(env) / Path(DEFAULT_SVR).name
        p = Path(self.svr)
        return p if p.is_absolute() else REPO_ROOT / p


_RANGES = {
    "fit_seed": (0, 2**31 - 1, True), "heldout_seed": (0, 2**31 - 1, True),
    "duration": (1.0, 60.0, False), "repetitions": (1, 10, True), "stride": (1, 100, True),
    "starts": (1, 64, True), "seed": (0, 2**31 - 1, True), "steps": (0, 100000, True),
    "learning_rate": (1e-5, 1.0, False), "lag_substeps": (1, 16, True),
    "frame_fits": (1, 16, True), "frame_margin": (0.0, 1e6, False),
    "sector_angles": (2, 32, True), "sector_heights": (1, 16, True),
}


def sensor_fit_config_from_dict(table: dict[str, Any]) -> SensorFitConfig:
    """The checked :class:`SensorFitConfig` of a parsed TOML table (errors name the field,
    the value and the range)."""
    section = "calibrate_sensor"
    known = set(_RANGES) | {"tflite", "fitted", "profiles", "bounds", "sensor", "frames",
                            "grid", "svr"}
    check_unknown(section, table, known)
    kw: dict[str, Any] = {}
    for name, (lo, hi, integer) in _RANGES.items():
        if name in table:
            value = table[name] if integer else as_float(table[name])
            kw[name] = check_number(section, name, value, lo, hi, integer=integer)
    if "tflite" in table:
        if not isinstance(table["tflite"], str) or not table["tflite"]:
            raise ConfigError(f"{section}.tflite: expected a file path, got {table['tflite']!r}")
        kw["tflite"] = table["tflite"]
    if "svr" in table:
        if not isinstance(table["svr"], str) or not table["svr"]:
            raise ConfigError(f"{section}.svr: expected a file prefix, got {table['svr']!r}")
        kw["svr"] = table["svr"]
    if "grid" in table:
        check_choices(section, "grid", [table["grid"]], GRIDS)
        kw["grid"] = table["grid"]
    if table.get("frames") == ["all"]:
        table = {**table, "frames": list(FRAMES)}
    for name, allowed in (("fitted", tuple(PLAUSIBLE)), ("profiles", PROFILES),
                          ("frames", tuple(FRAMES))):
        if name in table:
            values = table[name]
            if not isinstance(values, list) or not values:
                raise ConfigError(f"{section}.{name}: expected a non-empty list of "
                                  f"{list(allowed)}, got {values!r}")
            check_choices(section, name, values, allowed)
            if len(set(values)) != len(values):
                raise ConfigError(f"{section}.{name}: repeated entries in {values}")
            kw[name] = tuple(values)
    if "bounds" in table:
        bounds = table["bounds"]
        if not isinstance(bounds, dict):
            raise ConfigError(f"[{section}.bounds] must be a table of name = [lo, hi], "
                              f"got {bounds!r}")
        check_unknown(f"{section}.bounds", bounds, PLAUSIBLE)
        out = []
        for name, pair in bounds.items():
            lo_a, hi_a = SENSOR[name].lo, SENSOR[name].hi
            if (not isinstance(pair, list) or len(pair) != 2):
                raise ConfigError(f"{section}.bounds.{name}: expected [lo, hi], got {pair!r}")
            lo = check_number(f"{section}.bounds", f"{name}[0]", as_float(pair[0]), lo_a, hi_a)
            hi = check_number(f"{section}.bounds", f"{name}[1]", as_float(pair[1]), lo_a, hi_a)
            if not lo < hi:
                raise ConfigError(f"{section}.bounds.{name} = {pair}: lo must be below hi")
            out.append((name, float(lo), float(hi)))
        kw["bounds"] = tuple(out)
    if "sensor" in table:
        values = table["sensor"]
        if not isinstance(values, dict):
            raise ConfigError(f"[{section}.sensor] must be a table, got {values!r}")
        check_unknown(f"{section}.sensor", values, SENSOR)
        fields = {}
        for name, value in values.items():
            fields[name] = float(check_number(f"{section}.sensor", name, as_float(value),
                                              SENSOR[name].lo, SENSOR[name].hi))
        kw["sensor"] = BumperSensor().replace(**fields)
    config = SensorFitConfig(**kw)
    if config.frame_fits > len(config.frames):
        raise ConfigError(f"{section}.frame_fits = {config.frame_fits}: at most the "
                          f"{len(config.frames)} candidate frames")
    for name, (lo, hi) in config.box().items():
        default = float(getattr(config.sensor, name))
        if not lo <= default <= hi:
            # The first start is the base sensor; outside the box it would be clipped silently.
            raise ConfigError(f"{section}.sensor.{name} = {default} is outside its fit range "
                              f"[{lo}, {hi}] (set [{section}.bounds] or the base value)")
    return config


def load_sensor_fit_config(path) -> SensorFitConfig:
    return load(path, sensor_fit_config_from_dict)


def config_to_dict(config: SensorFitConfig) -> dict[str, Any]:
    d = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name != "sensor"}
    d["fitted"], d["profiles"] = list(config.fitted), list(config.profiles)
    d["frames"] = list(config.frames)
    d["bounds"] = {n: [lo, hi] for n, lo, hi in config.bounds}
    d["sensor"] = sensor_dict(config.sensor)
    return d


def sensor_dict(sensor: BumperSensor) -> dict[str, float]:
    return {f.name: float(getattr(sensor, f.name)) for f in dataclasses.fields(sensor)}


# ---------------------------------------------------------------------------------------
# The calibration grid as arrays, and the reading model


#: The calibration grids the fit can use (:attr:`SensorFitConfig.grid`).
GRIDS = ("full", "svr")
#: The support vectors entering the sector: |(F_x, F_y)| above this [N] (a direction and a
#: lever arm of smaller forces are noise); the sector's quantiles.
SECTOR_MIN_FORCE = 20.0
SECTOR_QUANTILES = (0.05, 0.95)


def svr_sector(prefix, radius: float = 0.33, min_force: float = SECTOR_MIN_FORCE,
               quantiles=SECTOR_QUANTILES) -> dict[str, Any]:
    """The range of the real training inputs, from the published ν-SVRs' support vectors
    (``PREFIX_{Fx,Fy,Tz}.npz``: ``sv`` standardised by ``mu``, ``sigma``; inputs raw F_x,
    F_y, M_x, M_y, M_z), pooled, those with |(F_x, F_y)| > ``min_force``:

    direction: quantiles of atan2(F_x, F_y) [rad] (γ of a frictionless push, SPEC §2);
    height: quantiles of the lever arm h of (M_x, M_y) = h (F_y, −F_x) (our reading's
    lever-arm moments, :func:`jaxslide.model.planar.sensor_output`), least squares per
    vector, h = (M_x F_y − M_y F_x) / |F|² [m];
    tangential_ratio: the upper quantile of |M_z| / (r_b |F|) (M_z = −r_b f_t).
    """
    vectors = []
    for name in ("Fx", "Fy", "Tz"):
        path = Path(f"{prefix}_{name}.npz")
        if not path.is_file():
            raise FileNotFoundError(f"the published SVR file {path} does not exist (config "
                                    "field 'svr', or $JAXSLIDE_REFERENCE for the default)")
        d = np.load(path)
        vectors.append(np.asarray(d["sv"], np.float64) * d["sigma"] + d["mu"])
    fx, fy, mx, my, mz = np.concatenate(vectors).T
    force = np.hypot(fx, fy)
    keep = force > min_force
    fx, fy, mx, my, mz, force = (x[keep] for x in (fx, fy, mx, my, mz, force))
    q = np.asarray(quantiles, float)
    direction = np.quantile(np.arctan2(fx, fy), q)
    height = np.quantile((mx * fy - my * fx) / force ** 2, q)
    ratio = float(np.quantile(np.abs(mz) / (radius * force), q[-1]))
    return {"vectors": int(keep.sum()), "min_force": min_force, "quantiles": q.tolist(),
            "direction": direction.tolist(), "direction_deg": np.degrees(direction).tolist(),
            "height": height.tolist(), "tangential_ratio": ratio}


def sector_grid_settings(config: SensorFitConfig) -> dict[str, Any] | None:
    """None for the full grid; for ``grid = "svr"`` the sector and the grid it gives:
    ``sector_angles`` angles evenly over the direction quantiles, ``sector_heights`` rows
    evenly over the lever-arm quantiles, the tangential ratio's upper quantile."""
    if config.grid == "full":
        return None
    sector = svr_sector(config.svr_prefix(), float(BumperGeometry().radius))
    return {**sector,
            "angles": np.linspace(*sector["direction"], config.sector_angles).tolist(),
            "heights": np.linspace(*sector["height"], config.sector_heights).tolist()}


class GridData(NamedTuple):
    """The applied side of a calibration grid (the paper's procedure, SPEC §8).

    angle: (S,) contact angle γ [rad];  height: (S,) nominal row height [m]
    normal, friction: (S, T400) applied f_n, f_t at 400 Hz [N]
    noise: (S, T200, 6) standard-normal draws of the sensor noise
    applied: (S, T200, 3) reference wrench (F_x, F_y, M_z) in S [N, N, N·m]
    profile: (S,) profile index into calibration.PROFILES
    """

    angle: np.ndarray
    height: np.ndarray
    normal: np.ndarray
    friction: np.ndarray
    noise: np.ndarray
    applied: np.ndarray
    profile: np.ndarray


def calibration_config(config: SensorFitConfig, seed: int,
                       sector: dict | None = None) -> CalibrationConfig:
    """The calibration procedure's settings of one grid (the default 9 × 4 grid; with
    ``sector`` (:func:`sector_grid_settings`) its rows and tangential ratio)."""
    extra = {} if sector is None else {
        "angle_count": len(sector["angles"]), "heights": tuple(sector["heights"]),
        "tangential_ratio": sector["tangential_ratio"]}
    return CalibrationConfig(duration=config.duration, repetitions=config.repetitions,
                             profiles=config.profiles, seed=seed,
                             lag_substeps=config.lag_substeps, sensor=config.sensor, **extra)


def grid_data(cal: CalibrationConfig, angles=None) -> GridData:
    """The training recordings (stream 0) of ``cal``'s grid, exactly the forces and noise
    draws :func:`jaxslide.estimation.calibration.generate_calibration` uses for them
    (``angles``: the contact angles instead of the symmetric grid's [rad])."""
    from jaxslide.estimation import calibration as c

    parts = []
    angles = c.grid_angles(cal) if angles is None else np.asarray(angles, float)
    heights = np.asarray(cal.heights, float)
    for profile in cal.profiles:
        pid = PROFILES.index(profile)
        a_idx, h_idx, _ = np.meshgrid(np.arange(angles.size), np.arange(heights.size),
                                      np.arange(cal.repetitions), indexing="ij")
        a_idx, h_idx = a_idx.ravel(), h_idx.ravel()
        count = a_idx.size
        normal, friction = c.profile_forces(
            profile, np.random.default_rng([cal.seed, 0, pid]), count, cal)
        noise = np.random.default_rng([cal.seed, 0, pid, 1]).standard_normal(
            (count, cal.samples, 6), np.float32)
        angle = angles[a_idx].astype(np.float32)
        applied = np.asarray(contact_wrench(jnp.asarray(angle)[:, None],
                                            normal[:, ::c.DECIMATION].astype(np.float32),
                                            friction[:, ::c.DECIMATION].astype(np.float32),
                                            cal.geometry), np.float32)
        parts.append(GridData(angle, heights[h_idx].astype(np.float32),
                              normal.astype(np.float32), friction.astype(np.float32), noise,
                              applied, np.full(count, pid, np.int32)))
    return GridData(*(np.concatenate(f) for f in zip(*parts)))


def readings(sensor: BumperSensor, geometry: BumperGeometry, grid: GridData,
             substeps: int = 4):
    """(S, T200, 6) our on-board reading of the grid for ``sensor``; the rows sit at
    nominal height + ``sensor.contact_height`` (the shell shifted against the sensor)."""
    from jaxslide.estimation.calibration import on_board_reading

    height = jnp.asarray(grid.height) + sensor.contact_height
    return on_board_reading(sensor, geometry, jnp.asarray(grid.angle), height,
                            jnp.asarray(grid.normal), jnp.asarray(grid.friction),
                            jnp.asarray(grid.noise), substeps=substeps)


def windows(reading, stride: int = 1):
    """(S, T, 6) → (S, ⌈T / stride⌉, 6, 6): the 6-sample window ending at every
    ``stride``-th sample, oldest first, zeros before the recording starts (as the runtime
    and :func:`jaxslide.estimation.dataset.windows`)."""
    from jaxslide.estimation.lstm import WINDOW

    padded = jnp.concatenate([jnp.zeros(reading.shape[:1] + (WINDOW - 1, reading.shape[-1]),
                                        reading.dtype), reading], 1)
    t = reading.shape[1]
    stacked = jnp.stack([padded[:, k:k + t] for k in range(WINDOW)], 2)  # (S, T, 6, 6)
    return stacked[:, ::stride]


# ---------------------------------------------------------------------------------------
# The fit


class Problem(NamedTuple):
    """What the loss needs. ``estimate``: windows (..., 6, 6) → (..., K); ``target``:
    (S, ⌈T / stride⌉, K); ``scale``: (K,) residual units."""

    base: BumperSensor
    geometry: BumperGeometry
    grid: GridData
    names: tuple
    lo: np.ndarray
    hi: np.ndarray
    estimate: Callable
    target: Any
    scale: np.ndarray
    stride: int
    substeps: int


def make_problem(config: SensorFitConfig, grid: GridData, estimate: Callable, target=None,
                 scale=RESIDUAL_SCALE, geometry: BumperGeometry | None = None) -> Problem:
    """The fit of ``config``'s fields on ``grid``; ``target`` defaults to the applied wrench
    (the published network's task), ``scale`` to the paper's Table I RNN test std."""
    geometry = BumperGeometry() if geometry is None else geometry
    box = config.box()
    names = tuple(config.fitted)
    if target is None:
        target = grid.applied[:, ::config.stride]
    return Problem(config.sensor, geometry, grid, names,
                   np.array([box[n][0] for n in names], np.float32),
                   np.array([box[n][1] for n in names], np.float32),
                   estimate, jnp.asarray(target), jnp.asarray(scale, jnp.float32),
                   config.stride, config.lag_substeps)


def sensor_of(problem: Problem, theta) -> BumperSensor:
    return problem.base.replace(**{n: theta[i] for i, n in enumerate(problem.names)})


def theta_of_unit(problem: Problem, u):
    return problem.lo + (problem.hi - problem.lo) * u


def unit_of_theta(problem: Problem, theta) -> np.ndarray:
    return (np.asarray(theta, np.float64) - problem.lo) / (problem.hi - problem.lo)


def unit_of_z(z):
    """u(z) = (1 + sin z) / 2 (the sin map of :mod:`jaxslide.tune.gains`)."""
    from jaxslide.tune.gains import unit
    return unit(z)


def z_of_unit(u) -> np.ndarray:
    from jaxslide.tune.gains import from_unit
    return from_unit(np.asarray(u, np.float64), START_MARGIN)


def estimates(problem: Problem, theta):
    """(S, ⌈T / stride⌉, K) the estimator's output on our readings for θ."""
    reading = readings(sensor_of(problem, theta), problem.geometry, problem.grid,
                       problem.substeps)
    return problem.estimate(windows(reading, problem.stride))


def residuals_of_unit(problem: Problem, u):
    """(S · ⌈T / stride⌉ · K,) residuals (estimate − target) / scale at unit values u."""
    est = estimates(problem, theta_of_unit(problem, u))
    return ((est - problem.target) / problem.scale).reshape(-1)


def loss_of_unit(problem: Problem, u):
    """Mean over windows of Σ_k r_k² (≈ K where the errors are the paper's std)."""
    r = residuals_of_unit(problem, u)
    return jnp.sum(r ** 2) / (r.shape[0] / problem.scale.shape[0])


def loss_of_z(problem: Problem, z):
    return loss_of_unit(problem, unit_of_z(z))


class StartResult(NamedTuple):
    start_unit: np.ndarray
    unit: np.ndarray
    loss_history: np.ndarray
    seconds: float


def fit(problem: Problem, starts_unit: np.ndarray, steps: int, learning_rate: float,
        progress: Callable | None = None) -> list[StartResult]:
    """Adam on z (cosine-decayed step) from each start (rows of ``starts_unit``, unit
    values); the best iterate of each start is kept."""
    import optax

    value_and_grad = jax.jit(jax.value_and_grad(lambda z: loss_of_z(problem, z)))
    # Cosine decay to 5 % of the step: a constant step circles the minimum at its own size in
    # the ill-conditioned directions (the bypass terms trade off against each other).
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, max(steps, 1), alpha=0.05))
    results = []
    for k, u0 in enumerate(np.asarray(starts_unit)):
        t0 = time.perf_counter()
        z = jnp.asarray(z_of_unit(u0), jnp.float32)
        state = opt.init(z)
        best_loss, best_z, history = math.inf, z, []
        for step in range(steps + 1):
            value, grad = value_and_grad(z)
            value = float(value)
            history.append(value)
            if value < best_loss:
                best_loss, best_z = value, z
            if step == steps:
                break
            updates, state = opt.update(grad, state, z)
            z = optax.apply_updates(z, updates)
            if progress is not None:
                progress(k, step, value)
        results.append(StartResult(np.asarray(u0), np.asarray(unit_of_z(best_z)),
                                   np.asarray(history), time.perf_counter() - t0))
    return results


def start_units(problem: Problem, count: int, seed: int) -> np.ndarray:
    """(count, p) unit starts: the base sensor first, then uniform draws."""
    first = np.clip(unit_of_theta(problem, [float(getattr(problem.base, n))
                                            for n in problem.names]), 0.0, 1.0)
    rng = np.random.default_rng([seed, 15])
    draws = rng.uniform(0.05, 0.95, (count - 1, len(problem.names)))
    return np.concatenate([first[None], draws]) if count > 1 else first[None]


def identifiability(problem: Problem, u) -> dict[str, Any]:
    """Jacobian of the residuals w.r.t. the unit-scaled parameters at u (forward mode):
    singular values, right singular vectors and the Laplace std s·√diag((JᵀJ)⁻¹), in unit
    and in physical values."""
    u = jnp.asarray(u, jnp.float32)
    res = jax.jit(lambda v: residuals_of_unit(problem, v))
    r = np.asarray(res(u), np.float64)
    jac = np.asarray(jax.jit(jax.jacfwd(res))(u), np.float64)
    n, p = jac.shape
    s2 = float(r @ r) / max(n - p, 1)
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    info = jac.T @ jac
    cov = s2 * np.linalg.pinv(info, rcond=1e-12)
    std_u = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    span = problem.hi.astype(np.float64) - problem.lo
    corr = cov / np.maximum(np.outer(std_u, std_u), 1e-300)
    return {"residuals": int(n), "residual_variance": s2,
            "singular_values": sv.tolist(),
            "condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf,
            "right_singular_vectors": {f"v{k}": dict(zip(problem.names, vt[k].tolist()))
                                       for k in range(p)},
            "laplace_std_unit": dict(zip(problem.names, std_u.tolist())),
            "laplace_std": dict(zip(problem.names, (std_u * span).tolist())),
            "correlation": {a: dict(zip(problem.names, corr[i].tolist()))
                            for i, a in enumerate(problem.names)}}


def error_stats(est: np.ndarray, applied: np.ndarray, profile: np.ndarray) -> dict[str, Any]:
    """Error (estimate − applied) mean and std per component, pooled and per profile."""
    def stats(e):
        return {a: {"mean": float(e[..., k].mean()), "std": float(e[..., k].std())}
                for k, a in enumerate(AXES)}

    err = np.asarray(est, np.float64) - np.asarray(applied, np.float64)
    out = {"pooled": stats(err)}
    for pid in np.unique(profile):
        out[PROFILES[int(pid)]] = stats(err[profile == pid])
    return out


# ---------------------------------------------------------------------------------------
# The real sensor's frame against S: a discrete search


class Frame(NamedTuple):
    """A candidate convention of the real sensor against S.

    name: e.g. ``"Rz0"``, ``"Rz90·Ry180"``, ``"Rz180/reaction"``
    rotation: (3, 3) R, a proper rotation: a vector v_S in S reads R v_S in the real
        sensor's axes (forces and moments alike)
    output_sign: +1 the network returns the applied wrench in the real axes, −1 the
        reaction (the wrench the bumper applies to the obstacle)
    """

    name: str
    rotation: np.ndarray
    output_sign: float


def _rotation(quarter_turns: int, flip: bool) -> np.ndarray:
    """R = Rz(k · 90°) · Ry(180°)^flip, exact integers."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][quarter_turns % 4]
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)
    return rz @ (np.diag([-1.0, 1.0, -1.0]).astype(np.float32) if flip else np.eye(3, dtype=np.float32))


def _frames() -> dict[str, Frame]:
    out = {}
    for flip in (False, True):
        for k in range(4):
            for sign in (1.0, -1.0):
                name = f"Rz{90 * k}" + ("·Ry180" if flip else "") + ("" if sign > 0 else "/reaction")
                out[name] = Frame(name, _rotation(k, flip), sign)
    return out


#: The 16 candidates: the proper rotations that keep z_S on the real z axis up to sign
#: (Rz by multiples of 90°, each with or without the flip of z, Ry(180°)), each with the
#: output as the applied wrench or as its reaction. ``"Rz0"`` is SPEC §1's S itself.
FRAMES = _frames()
IDENTITY_FRAME = "Rz0"


def frame_input_matrix(frame: Frame) -> np.ndarray:
    """(6, 6) T_in: the real sensor's reading (F, M) = (R F_S, R M_S) = T_in · reading_S."""
    t = np.zeros((6, 6), np.float32)
    t[:3, :3] = t[3:, 3:] = frame.rotation
    return t


def frame_output_matrix(frame: Frame) -> np.ndarray:
    """(3, 3) T_out: the network's (F_x, F_y, M_z) in the real axes → in S,
    σ · ((Rᵀ)_xy block, R_zz) (R keeps the z axis, so the blocks do not mix)."""
    r = frame.rotation
    t = np.zeros((3, 3), np.float32)
    t[:2, :2] = r.T[:2, :2]
    t[2, 2] = r[2, 2]
    return frame.output_sign * t


def framed(estimate: Callable, frame: Frame) -> Callable:
    """The estimator read through ``frame``: S windows (..., 6, 6) → S estimates (..., 3)."""
    t_in = jnp.asarray(frame_input_matrix(frame))
    t_out = jnp.asarray(frame_output_matrix(frame))
    return lambda w: estimate(w @ t_in.T) @ t_out.T


def frame_signs(frame: Frame) -> tuple[np.ndarray, np.ndarray] | None:
    """(input signs (6,), output signs (3,)) where ``frame`` is a pure sign change per
    channel (T_in, T_out diagonal); None where it permutes axes (Rz90, Rz270)."""
    t_in, t_out = frame_input_matrix(frame), frame_output_matrix(frame)
    if np.count_nonzero(t_in - np.diag(np.diag(t_in))) or np.count_nonzero(
            t_out - np.diag(np.diag(t_out))):
        return None
    return np.diag(t_in).copy(), np.diag(t_out).copy()


def frame_weights(weights, frame: Frame):
    """The LSTM weights that read S windows as ``weights`` reads the real sensor's, for a
    sign frame (:func:`frame_signs`; None otherwise): the input signs folded into the rows
    of the LSTM's input kernels, the output signs into each head's last (linear) layer.
    Exact: ``predict(frame_weights(w, f), x) == framed(predict(w, ·), f)(x)``. A weights
    file carries it to ``--estimators lstm --estimator-weights``."""
    from jaxslide.estimation.lstm import HEADS, OUTPUTS

    signs = frame_signs(frame)
    if signs is None:
        return None
    sign_in, sign_out = (jnp.asarray(x, jnp.float32) for x in signs)
    params = jax.tree_util.tree_map(lambda x: x, weights.params)
    for gate in ("ii", "if", "ig", "io"):
        params["lstm"][gate] = {**params["lstm"][gate],
                                "kernel": sign_in[:, None] * params["lstm"][gate]["kernel"]}
    for k, head in enumerate(OUTPUTS):
        last = f"{head}_{len(HEADS[head]) - 1}"
        params[last] = {n: sign_out[k] * v for n, v in params[last].items()}
    return dataclasses.replace(weights, params=params)


def score_frames(problem: Problem, u, names=None) -> dict[str, float]:
    """Loss on ``problem``'s grid at unit values u of each candidate frame (the continuous
    fit's loss, the network read through the frame), best first."""
    names = tuple(FRAMES) if names is None else tuple(names)
    reading = readings(sensor_of(problem, theta_of_unit(problem, jnp.asarray(u, jnp.float32))),
                       problem.geometry, problem.grid, problem.substeps)
    win = jax.jit(lambda r: windows(r, problem.stride))(reading)


    @jax.jit  # one compilation: the frame's matrices are arguments
    def loss(t_in, t_out):
        r = (problem.estimate(win @ t_in.T) @ t_out.T - problem.target) / problem.scale
        return jnp.mean(jnp.sum(r ** 2, -1))

    scores = {n: float(loss(jnp.asarray(frame_input_matrix(FRAMES[n])),
                            jnp.asarray(frame_output_matrix(FRAMES[n])))) for n in names}
    return dict(sorted(scores.items(), key=lambda kv: kv[1]))


def select_frame(heldout: dict[str, float], zero_loss: float, margin: float = FRAME_MARGIN,
                 identity: str = IDENTITY_FRAME) -> tuple[str, str]:
    """The selection rule: (kept frame, the reason in words). ``heldout``: each fitted
    candidate's held-out loss (S = ``identity`` among them). S is kept unless a candidate's
    loss is below S's by more than ``margin`` AND below ``zero_loss`` (the loss of
    estimating zero) by more than ``margin``: a frame that does not beat an estimate of zero
    explains nothing, it only silences the network (and one that beats it by a hair, e.g. an
    output scaled towards zero, no more). Of those that pass, the lowest wins."""
    if identity not in heldout:
        raise ValueError(f"the rule needs S ({identity}) among the fitted frames, got "
                         f"{list(heldout)}")
    ref = heldout[identity]
    passing = {n: v for n, v in heldout.items()
               if n != identity and v < ref - margin and v < zero_loss - margin}
    if passing:
        best = min(passing, key=passing.get)
        return best, (f"{best} held-out loss {passing[best]:.2f} beats S's {ref:.2f} and the "
                      f"zero estimate's {zero_loss:.2f} by more than the margin {margin:g}")
    others = {n: v for n, v in heldout.items() if n != identity}
    if not others:
        return identity, f"S ({identity}) is the only candidate fitted (held-out loss {ref:.2f})"
    best = min(others, key=others.get)
    why = []
    if not others[best] < ref - margin:
        why.append(f"S's {ref:.2f}")
    if not others[best] < zero_loss - margin:
        why.append(f"the zero estimate's {zero_loss:.2f}")
    return identity, (f"S ({identity}) kept: the best other frame {best} (held-out loss "
                      f"{others[best]:.2f}) does not beat " + " nor ".join(why)
                      + f" by the margin {margin:g}")


# ---------------------------------------------------------------------------------------
# The command


def _network(config: SensorFitConfig):
    from jaxslide.estimation import lstm
    from jaxslide.estimation.tflite_import import import_tflite

    path = config.tflite_path()
    if not path.is_file():
        raise FileNotFoundError(
            f"the published estimator {path} does not exist (config field 'tflite', relative "
            f"to the repository root {REPO_ROOT}, or $JAXSLIDE_REFERENCE for the default; "
            "it is the paper's "
            "qolo_bumper_lstm.tflite, see ../shared/reference/README.md)")
    weights = import_tflite(path)
    return weights, (lambda w: lstm.predict(weights, w))


def _plot(path: Path, grid: GridData, before: np.ndarray, after: np.ndarray, stride: int,
          recording: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    applied = grid.applied[:, ::stride]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    t = np.arange(applied.shape[1]) * stride / 200.0
    for k, axis in enumerate(AXES):
        ax = axes[0, k]
        ax.plot(t, applied[recording, :, k], "k", lw=1.2, label="applied")
        ax.plot(t, before[recording, :, k], "tab:red", lw=0.9, label="network, default sensor")
        ax.plot(t, after[recording, :, k], "tab:blue", lw=0.9, label="network, fitted sensor")
        ax.set_title(f"{axis}: one held-out recording (γ = "
                     f"{np.degrees(grid.angle[recording]):.0f}°, h = "
                     f"{grid.height[recording]:+.2f} m, {PROFILES[grid.profile[recording]]})",
                     fontsize=8)
        ax.set_xlabel("t [s]")
        ax = axes[1, k]
        a = applied[..., k].ravel()
        for est, c, lab in ((before, "tab:red", "default"), (after, "tab:blue", "fitted")):
            ax.plot(a[::7], est[..., k].ravel()[::7], ".", ms=1.5, color=c, alpha=0.4,
                    label=lab)
        lim = [a.min(), a.max()]
        ax.plot(lim, lim, "k--", lw=0.8)
        ax.set_xlabel(f"applied {axis}")
        ax.set_ylabel(f"estimated {axis}")
    axes[0, 0].legend(fontsize=7)
    axes[1, 0].legend(fontsize=7, markerscale=6)
    fig.suptitle("The published network on our simulated readings of the held-out grid")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(config: SensorFitConfig, out: Path, log=print) -> dict[str, Any]:
    """The whole command: fit, held-out evaluation, identifiability, files. Returns fit.json's
    content."""
    from jaxslide.model.plant_file import write_plant

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    weights, net = _network(config)
    t0 = time.perf_counter()
    sector = sector_grid_settings(config)
    angles = None if sector is None else sector["angles"]
    grid = grid_data(calibration_config(config, config.fit_seed, sector), angles)
    held = grid_data(calibration_config(config, config.heldout_seed, sector), angles)
    plain = make_problem(config, grid, net)
    if sector is not None:
        log(f"sector-matched grid from {sector['vectors']} SVR support vectors (|F| > "
            f"{sector['min_force']:g} N, quantiles {sector['quantiles']}): angles "
            f"{sector['direction_deg'][0]:.1f}…{sector['direction_deg'][1]:.1f}°, heights "
            f"{sector['height'][0]:+.4f}…{sector['height'][1]:+.4f} m, tangential ratio "
            f"{sector['tangential_ratio']:.3f}")
    log(f"grid: {grid.angle.size} recordings × {grid.applied.shape[1]} samples (fit, seed "
        f"{config.fit_seed}), the same held out (seed {config.heldout_seed}); fitting "
        f"{', '.join(plain.names)}")

    starts = start_units(plain, config.starts, config.seed)
    held_target = jnp.asarray(held.applied[:, ::config.stride])
    zero_loss = float(np.mean(np.sum((np.asarray(held_target) / RESIDUAL_SCALE) ** 2, -1)))
    # The discrete part: every candidate frame scored at the default sensor, the best
    # ``frame_fits`` (and S) fitted continuously, the rule (select_frame) on their held-out
    # losses chooses.
    frame_scores = score_frames(plain, starts[0], config.frames)
    log("frames at the default sensor (loss): " + ", ".join(
        f"{n} {v:.1f}" for n, v in frame_scores.items()))
    to_fit = list(frame_scores)[:config.frame_fits]
    if IDENTITY_FRAME not in to_fit:
        to_fit.append(IDENTITY_FRAME)
    frame_results, frame_heldout = {}, {}
    for name in to_fit:
        log(f"frame {name}:")

        def progress(k, step, value):
            if step % 25 == 0:
                log(f"  start {k}: step {step:4d}  loss {value:.4f}")

        res = fit(plain._replace(estimate=framed(net, FRAMES[name])), starts,
                  config.steps, config.learning_rate, progress)
        frame_results[name] = res
        u_name = res[min(range(len(res)), key=lambda k: res[k].loss_history.min())].unit
        hp = plain._replace(estimate=framed(net, FRAMES[name]), grid=held, target=held_target)
        frame_heldout[name] = float(jax.jit(lambda u, hp=hp: loss_of_unit(hp, u))(
            jnp.asarray(u_name, jnp.float32)))
    frame_fitted = {n: float(min(r.loss_history.min() for r in res))
                    for n, res in frame_results.items()}
    chosen, reason = select_frame(frame_heldout, zero_loss, config.frame_margin)
    problem = plain._replace(estimate=framed(net, FRAMES[chosen]))
    held_problem = problem._replace(grid=held, target=held_target)
    results = frame_results[chosen]
    log("frames fitted, held-out loss: " + ", ".join(
        f"{n} {v:.2f}" for n, v in frame_heldout.items()) + f"; zero estimate {zero_loss:.2f}")
    log(f"frame kept: {chosen}: {reason}")
    best = min(range(len(results)), key=lambda k: results[k].loss_history.min())
    u_best = results[best].unit
    theta_best = np.asarray(theta_of_unit(problem, u_best), np.float64)
    fitted = problem.base.replace(**{n: float(theta_best[i]) for i, n in enumerate(problem.names)})
    u_default = starts[0]
    # "default": the default sensor read in S (SPEC §1, the previous convention); "frame":
    # the default sensor in the chosen frame; "fitted": the fitted sensor in the chosen frame.
    estimators = {"default": plain.estimate, "frame": problem.estimate,
                  "fitted": problem.estimate}
    estimate = {w: jax.jit(lambda grid, u, e=e: estimates(problem._replace(grid=grid, estimate=e),
                                                          theta_of_unit(problem, u)))
                for w, e in estimators.items()}

    errors = {}
    arrays = {}
    for split, p, g in (("fit", problem, grid), ("heldout", held_problem, held)):
        for which, u in (("default", u_default), ("frame", u_default), ("fitted", u_best)):
            est = np.asarray(estimate[which](p.grid, jnp.asarray(u, jnp.float32)))
            arrays[(split, which)] = est
            errors[f"{split}/{which}"] = error_stats(est, g.applied[:, ::config.stride],
                                                     np.repeat(g.profile[:, None],
                                                               est.shape[1], 1))
    scale = np.asarray(problem.scale)
    held_loss = {w: float(np.mean(np.sum(((arrays[("heldout", w)] - np.asarray(held_problem.target))
                                           / scale) ** 2, -1)))
                 for w in ("default", "frame", "fitted")}
    ident = identifiability(problem, u_best)
    seconds = time.perf_counter() - t0

    meta = {"source": "jaxslide calibrate sensor (issue 15, part 2): the simulated sensor "
                      "fitted so that the published LSTM recovers the applied wrench from "
                      "our readings of the 9 × 4 calibration grid",
            "tflite": str(config.tflite_path().name), "fitted": list(problem.names),
            "heldout_loss": held_loss["fitted"],
            "frame": {"name": chosen, "rotation": FRAMES[chosen].rotation.tolist(),
                      "output_sign": FRAMES[chosen].output_sign,
                      "meaning": "the real sensor reads R · (F_S, M_S); the published "
                                 "network's output is output_sign · R · (applied wrench in S); "
                                 "BumperSensor has no field for it: estimator.npz carries it "
                                 "where it is a sign per channel"}}
    write_plant(out / "sensor.json",
                {"sensor": {n: float(getattr(fitted, n)) for n in problem.names}}, meta=meta)
    report = {
        "format": "jaxslide-calibrate-sensor", "version": 1,
        "config": config_to_dict(config),
        "loss": "mean over windows of Σ_k ((network − applied)_k / σ_k)², σ = paper Table I "
                "RNN test std (9.99 N, 14.99 N, 0.82 N·m): 3 = the paper's errors",
        "plausible_ranges": {n: {"lo": float(problem.lo[i]), "hi": float(problem.hi[i]),
                                 "reason": PLAUSIBLE[n][2]}
                             for i, n in enumerate(problem.names)},
        "default": {n: float(getattr(problem.base, n)) for n in problem.names},
        "fitted": {n: float(theta_best[i]) for i, n in enumerate(problem.names)},
        "fitted_unit": dict(zip(problem.names, np.asarray(u_best).tolist())),
        "at_bound": [n for i, n in enumerate(problem.names)
                     if min(u_best[i], 1 - u_best[i]) < 0.01],
        "best_start": best,
        "starts": [{"start": dict(zip(problem.names,
                                      np.asarray(theta_of_unit(problem, r.start_unit)).tolist())),
                    "end": dict(zip(problem.names,
                                    np.asarray(theta_of_unit(problem, r.unit)).tolist())),
                    "loss_start": float(r.loss_history[0]),
                    "loss_best": float(r.loss_history.min()), "seconds": r.seconds}
                   for r in results],
        "loss_fit": {"default": float(results[0].loss_history[0]),
                     "fitted": float(results[best].loss_history.min())},
        "loss_heldout": held_loss,
        "loss_heldout_zero_estimate": zero_loss,
        "grid": {"kind": config.grid, "angles": grid_angles_of(grid),
                 "heights": sorted({float(h) for h in grid.height}), "sector": sector},
        "frame": {"chosen": chosen, "candidates": list(config.frames),
                  "score_at_default_sensor": frame_scores, "fitted_loss": frame_fitted,
                  "heldout_loss": frame_heldout, "zero_estimate_loss": zero_loss,
                  "rule": {"margin": config.frame_margin, "identity": IDENTITY_FRAME,
                           "statement": "keep S unless a candidate's fitted held-out loss is "
                                        "below S's and below the zero-estimate loss, each by "
                                        "more than the margin; the lowest such wins"},
                  "reason": reason,
                  "rotation": FRAMES[chosen].rotation.tolist(),
                  "output_sign": FRAMES[chosen].output_sign,
                  "estimator_file": None},
        "errors": errors,
        "paper_rnn_test": {a: {"mean": m, "std": s} for a, (m, s) in PAPER_RNN_TEST.items()},
        "identifiability": ident,
        "seconds": seconds,
    }
    folded = frame_weights(weights, FRAMES[chosen])
    if folded is not None:
        # The frame folded into the published weights: ``--estimators lstm
        # --estimator-weights DIR/estimator.npz`` reads our S readings as the real sensor.
        from jaxslide.estimation.lstm import save_weights
        save_weights(out / "estimator.npz", folded,
                     source=f"{config.tflite_path().name} read in frame {chosen} "
                            "(jaxslide calibrate sensor)")
        report["frame"]["estimator_file"] = "estimator.npz"
    (out / "fit.json").write_text(json.dumps(report, indent=1) + "\n")
    # The plotted recording: a mid-row, off-centre slow push.
    pick = int(np.argmax((held.profile == 0) & (np.abs(held.angle - np.pi / 6) < 0.2)))
    _plot(out / "errors.png", held, arrays[("heldout", "default")],
          arrays[("heldout", "fitted")], config.stride, pick)
    log(format_summary(report))
    return report


def grid_angles_of(grid: GridData) -> list[float]:
    return sorted({float(a) for a in grid.angle})


def format_summary(report: dict) -> str:
    fr = report["frame"]["chosen"]
    lines = ["held-out grid: the published network's error (estimate − applied), mean ± std",
             (f"{'':8s} {'default, S':>18s} {'default, ' + fr:>18s} {'fitted, ' + fr:>18s} "
              f"{'paper RNN test':>16s}")]
    for a in AXES:
        cells = [report["errors"][f"heldout/{w}"]["pooled"][a] for w in ("default", "frame",
                                                                          "fitted")]
        m, s = PAPER_RNN_TEST[a]
        lines.append(f"{a:8s} " + " ".join(f"{c['mean']:+8.2f} ± {c['std']:7.2f}" for c in cells)
                     + f" {m:+6.2f} ± {s:6.2f}")
    lh = report["loss_heldout"]
    lines.append(f"loss (3 = the paper's errors; {report['loss_heldout_zero_estimate']:.2f} = "
                 f"an estimate of zero): held-out {lh['default']:.2f} (S) → {lh['frame']:.2f} "
                 f"({fr}) → {lh['fitted']:.2f} (fitted)")
    ident = report["identifiability"]
    lines.append("fitted parameters (default → fitted ± Laplace std; range):")
    for n, v in report["fitted"].items():
        r = report["plausible_ranges"][n]
        lines.append(f"  {n:18s} {report['default'][n]:8.4f} → {v:8.4f} ± "
                     f"{ident['laplace_std'][n]:.2g}   [{r['lo']:g}, {r['hi']:g}]")
    lines.append("singular values of d residuals / d unit parameters: "
                 + ", ".join(f"{s:.3g}" for s in ident["singular_values"]))
    return "\n".join(lines)


def add_parser(calibrate_subparsers) -> None:
    """``jaxslide calibrate sensor --config FILE --out DIR``."""
    p = calibrate_subparsers.add_parser(
        "sensor", help="fit the simulated bumper sensor to the paper's published estimator",
        description="Fit the sensor model (contact height, bypass, lag, cross-talk) so that "
                    "the published LSTM, fed our simulated readings of the 9 x 4 calibration "
                    "grid, recovers the applied wrench; writes DIR/sensor.json (a plant file "
                    "for --plant), DIR/fit.json and DIR/errors.png.")
    p.add_argument("--config", default="configs/calibrate_sensor.toml",
                   help="fit config (default configs/calibrate_sensor.toml)")
    p.add_argument("--out", required=True, help="output directory")
    p.set_defaults(func=_command)


def _command(args) -> int:
    config = load_sensor_fit_config(args.config)
    run(config, Path(args.out))
    print(f"wrote {Path(args.out) / 'sensor.json'}, fit.json and errors.png")
    return 0
