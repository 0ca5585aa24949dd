"""Plant identification from the paper's Experiment A statistics (issue 15, part 1).

The plant's hand-set parameters are fitted, by gradient through the batched smooth-mode
simulation of Experiment A (:mod:`jaxslide.experiments.paper_speeds`: the paper's gains,
several jittered repetitions per speed), to what the paper measured (SPEC §9): Table II's
mean and spread of the sliding force per speed, the transient times, peaks above 150 N in
most runs, and recovery within about 1 s below 1 m/s.

Identified parameters (:data:`PARAMETERS`). Each lies in a *physically plausible* range,
narrower than what a plant file allows (:data:`jaxslide.ranges.PLANT`), with its source:

=============================  =========  ===============  =====  ===================================
parameter                      nominal    range            scale  source of the range
=============================  =========  ===============  =====  ===================================
servo.speed_bandwidth k_v      15 1/s     4 – 40 1/s       log    velocity loops of geared hub-motor
                                                                  drives close at ≈1–6 Hz (6–40
                                                                  rad/s); 4 rad/s: 0.75 s to 95 % of
                                                                  a speed step, the slowest usable
servo.max_drive_force F_max    120 N      90 – 300 N       lin    low: 45 kg × 2.0 m/s², the
                                                                  acceleration Qolo's own command
                                                                  limit asks for (qolo.MAX_ACCEL..);
                                                                  high: traction μ m g, μ ≈ 0.7
                                                                  (rubber on floor), 45 kg: 310 N
contact.padding_stiffness      4 N/mm     2 – 30 N/mm      log    low: the 150 N peak would push the
                                                                  shell 7.5 cm into its padding, the
                                                                  whole shell-to-frame gap; high:
                                                                  half the ISO/TS 15066 shin value
                                                                  (60 N/mm): above it the series
                                                                  stiffness is the body's
sensor.lag τ                   10 ms      2 – 50 ms        log    low: the Rokubi's own output filter
                                                                  (≥ 200 Hz); high: the 0.9 kg shell
                                                                  on its padding (ω ≈ √(k/m) ≥ 47
                                                                  rad/s at 2 N/mm) plus a 20 Hz
                                                                  filter. Acts only with a non-ideal
                                                                  estimator (``raw``, ``lstm``)
pedestrian.stance_stiffness    1000 N/m   ×0.3 – 3         log    quiet-stance ankle stiffness
                                                                  0.6–1.2 m g h (Loram & Lakie 2002;
                                                                  Winter 1998), 80 kg, h ≈ 0.9 m, as
                                                                  a spring at the body: 500–1000 N/m;
                                                                  ×0.6 relaxed, ×3 braced
                                                                  (co-contraction)
pedestrian.stance_damping      800 N·s/m  ×0.3 – 3         log    stance damping ratio ζ = c / (2√(k
                                                                  m)) ≈ 0.4–4 at the nominal k: from
                                                                  underdamped sway to the overdamped
                                                                  response of a braced stance
pedestrian.braced_force        250 N      ×0.6 – 1.6       lin    push-recovery studies: a standing
                                                                  adult resists 20–50 % of body
                                                                  weight (160–390 N at 80 kg) before
                                                                  stepping; 150–400 N
pedestrian.body_stiffness      60 N/mm    ×0.5 – 1.25      lin    ISO/TS 15066 Table A.2: shin 60,
                                                                  thigh 50 N/mm (bare); calf muscle
                                                                  and trousers soften it: 30–75 N/mm
pedestrian.friction            μ 0.25–.35 ×0.5 – 2         log    ABS shell on clothing textiles:
                                                                  μ ≈ 0.15–0.6 (dry polymer-on-fabric
                                                                  friction); the scenarios' draw ×
=============================  =========  ===============  =====  ===================================

The ``pedestrian.*`` entries are the factors of the plant's pedestrian table
(:class:`~jaxslide.model.params.PedestrianModel`: ``pedestrian.braced_force`` is its
``max_force``, the braced force of Experiment A's braced pedestrians), which the rollout
multiplies onto the generated arrays (``ped_stance_stiffness``, ``ped_stance_damping``,
``ped_max_force``, ``ped_body_stiffness``, ``friction``); their range is the factor's, the
physical values above.
The command latency (``SimConfig.latency_steps``) is a static integer: it is identified by a
grid over a few values, the continuous parameters fitted at each.

Reparametrisation: as the tuned gains (:mod:`jaxslide.tune.gains`), u(z) = (1 + sin z) / 2 ∈
[0, 1], value = lo + (hi − lo) u, or lo (hi / lo)^u on a log scale; u is the unit-scaled
parameter the identifiability analysis works in.

Statistics of one run (:func:`soft_statistics`), from the normal force f(t) on the sensed arc
at the 200 Hz control rate, after the onset (first f > F_a):

- transient, definition ``settle`` (SPEC §7, the project's ``transient_time``): until the
  start of the first window of ``hold`` seconds with |f − F_n| < band at every sample;
- transient, definition ``return``: until the force, after its peak, first falls below
  F_n + band (the end of the impact's overshoot; also the *recovery* time);
- sliding force: mean and variance of f over the samples after the transient while in
  contact (over all contact samples if it never ends); Table II pools the runs of a speed
  (law of total variance, as :func:`jaxslide.experiments.paper_speeds.speed_rows`).

The counted quantities are replaced by differentiable surrogates: the transient is the
expected time of a discrete hazard, T = dt Σ_{t ≥ onset} S_t, S_t = Π_{s ≤ t} (1 − p_s),
with p_s the probability that the event happens at s (for ``settle`` the product of the
window's logistic in-band weights σ((band − |f − F_n|) / w), |·| smoothed; for ``return``
σ((F_n + band − f) / w) after the peak); the sliding phase weights samples by 1 − S_t; "peak
> 150 N" is σ((peak − 150) / w_peak). The onset and peak sample indices, and whether a
contact is on the sensed arc (as the project's metrics decide it), are taken as they are
(piecewise constant): a smooth arc weight mis-counts the long stretches the contact spends
at the arc's edge, where it slides off onto the hull. :func:`exact_statistics` is the same with hard thresholds, for the
report.

Residuals (:func:`residuals`), in units of the paper's spread: per speed
(mean_sim − mean_paper) / σ_paper and (std_sim − std_paper) / SE, SE = std_paper / √(2(n − 1))
the standard error of a standard deviation estimated from n samples (n = ``std_samples``:
the paper's five collisions per speed); the pooled transient below 1 m/s and at 1.25 m/s by
the paper's ± values; one-sided hinges for the fraction of runs above 150 N ("most":
≥ ``peak_fraction``, σ = one run in five) and for the mean recovery time below 1 m/s
(≤ ``recovery_time``, σ the paper's 0.46 s). Loss Σ r² (−2 log-likelihood of Gaussian
residuals), so the Laplace approximation of the parameters' covariance is (JᵀJ)⁻¹.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.experiments.paper_speeds import PAPER_SPEEDS, PAPER_TABLE_II, PAPER_TRANSIENT
from jaxslide.model.params import PlantParams
from jaxslide.model.planar import ARC_HALF_WIDTH
from jaxslide.model.scenarios import Scenarios
from jaxslide.pytree import pytree_dataclass
from jaxslide.simulate import SimConfig, SimParams, simulate


@dataclasses.dataclass(frozen=True)
class Identified:
    """One identified parameter: where it lives, its plausible range and its scale.

    name: ``table.field`` of PlantParams, or ``pedestrian.*`` (a factor on a Scenarios array)
    unit: of the value (``×`` for a factor);  nominal: the hand-set value (1 for a factor)
    low, high: the plausible range;  log: scaled logarithmically between them
    source: where the range comes from (the module docstring's table)
    """

    name: str
    unit: str
    nominal: float
    low: float
    high: float
    log: bool
    source: str


PARAMETERS = {p.name: p for p in (
    Identified("servo.speed_bandwidth", "1/s", 15.0, 4.0, 40.0, True,
               "geared hub-motor velocity loops close at ~1-6 Hz (6-40 rad/s)"),
    Identified("servo.max_drive_force", "N", 120.0, 90.0, 300.0, False,
               "45 kg x 2 m/s^2 command limit .. traction 0.7 m g"),
    Identified("contact.padding_stiffness", "N/m", 4.0e3, 2.0e3, 3.0e4, True,
               "150 N within the shell-to-frame gap .. half the ISO/TS 15066 shin stiffness"),
    Identified("sensor.lag", "s", 0.01, 0.002, 0.05, True,
               "the F/T sensor's output filter .. the 0.9 kg shell on its padding"),
    Identified("pedestrian.stance_stiffness", "x", 1.0, 0.3, 3.0, True,
               "quiet-stance ankle stiffness 0.6-1.2 mgh (Loram & Lakie 2002), relaxed .. braced"),
    Identified("pedestrian.stance_damping", "x", 1.0, 0.3, 3.0, True,
               "stance damping ratio 0.4-4 at the nominal stiffness"),
    Identified("pedestrian.braced_force", "x", 1.0, 0.6, 1.6, False,
               "push recovery: 20-50 % of body weight before stepping (150-400 N)"),
    Identified("pedestrian.body_stiffness", "x", 1.0, 0.5, 1.25, False,
               "ISO/TS 15066 Table A.2 shin 60 / thigh 50 N/mm, softened by muscle and cloth"),
    Identified("pedestrian.friction", "x", 1.0, 0.5, 2.0, True,
               "ABS on clothing textiles: mu 0.15-0.6"),
)}
#: The PedestrianModel field (PlantParams.pedestrian) of each pedestrian factor.
PEDESTRIAN_FIELDS = {
    "pedestrian.stance_stiffness": "stance_stiffness",
    "pedestrian.stance_damping": "stance_damping",
    "pedestrian.braced_force": "max_force",
    "pedestrian.body_stiffness": "body_stiffness",
    "pedestrian.friction": "friction",
}
#: Identified by default (``sensor.lag`` acts only with a non-ideal estimator).
DEFAULT_IDENTIFIED = tuple(n for n in PARAMETERS if n != "sensor.lag")
#: Parameters that act only when the controller reads the sensor (not the ideal estimator).
SENSOR_PARAMETERS = ("sensor.lag",)
#: Transient definitions (module docstring).
DEFINITIONS = ("settle", "return")
#: z is kept where u(z) is this far inside [0, 1] (cos z ≠ 0: a parameter can leave a bound).
BOUND_MARGIN = 1e-3
Z_RANGE = (math.asin(2 * BOUND_MARGIN - 1), math.asin(1 - 2 * BOUND_MARGIN))
#: A fitted u this close to 0 or 1 counts as on its range bound (the bound is active).
ACTIVE_BOUND = 0.01
#: Additive weight of every contact sample in the soft sliding phase: where the transient
#: never ends, the phase falls back to all contact samples, as the hard metric does.
PHASE_FLOOR = 1e-6
#: Width of the smooth on-arc weight σ((π/2 − |γ|) / w) [rad].
ARC_WIDTH = 0.01
#: Log-weight of a window that would run past the horizon (it cannot settle).
NO_WINDOW = -1e4


def unit_to_value(p: Identified, u):
    """The value at unit coordinate u ∈ [0, 1] (traceable)."""
    if p.log:
        return p.low * (p.high / p.low) ** u
    return p.low + (p.high - p.low) * u


def value_to_unit(p: Identified, value):
    """Inverse of :func:`unit_to_value` (NumPy)."""
    value = np.asarray(value, float)
    if p.log:
        return np.log(value / p.low) / np.log(p.high / p.low)
    return (value - p.low) / (p.high - p.low)


def z_to_unit(z):
    """u(z) = (1 + sin z) / 2."""
    return 0.5 * (1.0 + jnp.sin(z))


def unit_to_z(u):
    """A z with u(z) = u, kept inside :data:`Z_RANGE` (NumPy)."""
    u = np.clip(np.asarray(u, float), BOUND_MARGIN, 1.0 - BOUND_MARGIN)
    return np.arcsin(2.0 * u - 1.0)


def values_from_unit(names, u) -> dict:
    """{name: value} at unit coordinates u (len(names),) (traceable)."""
    return {n: unit_to_value(PARAMETERS[n], u[i]) for i, n in enumerate(names)}


def check_names(names, section: str = "calibrate_plant.parameters") -> tuple[str, ...]:
    """``names`` as a tuple: at least one, each in :data:`PARAMETERS`, none twice."""
    from jaxslide.validate import ConfigError

    names = tuple(names)
    if not names:
        raise ConfigError(f"{section}: give at least one of {list(PARAMETERS)}")
    bad = [n for n in names if n not in PARAMETERS]
    if bad:
        raise ConfigError(f"{section} = {list(names)}: {bad} cannot be identified; known: "
                          f"{list(PARAMETERS)}")
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f"{section} = {list(names)} lists {twice} more than once")
    return names


def apply_values(values: dict, plant: PlantParams, scenarios: Scenarios):
    """(plant, scenarios) with ``values`` ({name: value}, traceable) in place: PlantParams
    fields replaced, the pedestrian factors set in ``plant.pedestrian`` (the rollout applies
    them to the scenarios; ``scenarios`` is returned as it is)."""
    for name, value in values.items():
        if name in PEDESTRIAN_FIELDS:
            table, field = "pedestrian", PEDESTRIAN_FIELDS[name]
        else:
            table, field = name.split(".")
        sub = getattr(plant, table).replace(**{field: value})
        plant = plant.replace(**{table: sub})
    return plant, scenarios


@dataclasses.dataclass(frozen=True)
class StatisticsConfig:
    """Thresholds and surrogate widths of the per-run statistics (static).

    band: [N] |f − F_n| < band is "in band";  hold: [s] settle window
    force_width: [N] width of the in-band and return logistic weights
    contact_force, contact_width: [N] a sample is in contact where f > contact_force (logistic
        of that width: zero force must weigh ≈ 0 over seconds out of contact)
    peak_threshold, peak_width: [N] "peak above 150 N" and its logistic width
    """

    band: float = 20.0
    hold: float = 0.2
    force_width: float = 0.5
    contact_force: float = 2.0
    contact_width: float = 0.25
    peak_threshold: float = 150.0
    peak_width: float = 5.0


def arc_force(trajectory, smooth: bool = True):
    """(N, T) normal force on the sensed bumper arc [N]: the pedestrians' forces weighted by
    the (smooth, or hard) on-arc indicator of their contact angle."""
    angle = jnp.abs(trajectory.contact_angle)
    if smooth:
        weight = jax.nn.sigmoid((ARC_HALF_WIDTH - angle) / ARC_WIDTH)
    else:
        weight = (angle < ARC_HALF_WIDTH).astype(trajectory.ped_force.dtype)
    return jnp.sum(weight * trajectory.ped_force, -1)


def _survival_time(p, after, dt):
    """dt Σ_{after} Π_{s ≤ t} (1 − p_s) and the survival S (T,): the expected time to a
    discrete event of hazard p (T,) counted from the first ``after`` sample."""
    log_s = jnp.cumsum(jnp.log1p(-jnp.clip(p, 0.0, 1.0 - 1e-7)))
    survival = jnp.exp(log_s)
    return dt * jnp.sum(jnp.where(after, survival, 0.0)), survival


def _phase_moments(weight, f):
    total = jnp.sum(weight)
    mean = jnp.sum(weight * f) / total
    var = jnp.maximum(jnp.sum(weight * f * f) / total - mean * mean, 0.0)
    return mean, var


def soft_statistics(f, force_limit, activation_force, dt, cfg: StatisticsConfig) -> dict:
    """Smooth statistics of one run from its arc force f (T,) [N] (module docstring).

    Returns a dict of scalars: ``peak`` [N], ``above`` σ((peak − 150) / w) [-],
    ``transient_<definition>`` [s], ``mean_<definition>``, ``var_<definition>`` [N], [N²]
    of the sliding phase after that transient.
    """
    t_len = f.shape[0]
    idx = jnp.arange(t_len)
    onset = jax.lax.stop_gradient(jnp.argmax(f > activation_force))
    after = idx >= onset
    contact = jax.nn.sigmoid((f - cfg.contact_force) / cfg.contact_width) * after
    w = cfg.force_width
    # settle: the window [t, t + hold) in band at every sample.
    hold = int(round(cfg.hold / dt))
    log_in = jax.nn.log_sigmoid((cfg.band - jnp.sqrt((f - force_limit) ** 2 + w * w)) / w)
    cums = jnp.concatenate([jnp.zeros(1, f.dtype), jnp.cumsum(log_in)])
    end = jnp.minimum(idx + hold, t_len)
    window = jnp.where(idx + hold <= t_len, cums[end] - cums[idx], NO_WINDOW)
    p_settle = jnp.where(after, jnp.exp(window), 0.0)
    settle, s_settle = _survival_time(p_settle, after, dt)
    # return: after the peak, the force back below F_n + band.
    peak_at = jax.lax.stop_gradient(jnp.argmax(jnp.where(after, f, -jnp.inf)))
    past_peak = idx > peak_at
    p_return = jnp.where(past_peak, jax.nn.sigmoid((force_limit + cfg.band - f) / w), 0.0)
    ret, s_return = _survival_time(p_return, past_peak, dt)
    # The first sample below the threshold ends it: that sample is counted, as the exact
    # statistic counts from the onset to it.
    ret = ret + dt * (peak_at - onset + 1).astype(f.dtype)
    peak = jnp.max(f)
    out = {"peak": peak, "above": jax.nn.sigmoid((peak - cfg.peak_threshold) / cfg.peak_width),
           "transient_settle": settle, "transient_return": ret}
    for name, survival in (("settle", s_settle), ("return", s_return)):
        mean, var = _phase_moments((1.0 - survival + PHASE_FLOOR) * contact, f)
        out[f"mean_{name}"], out[f"var_{name}"] = mean, var
    return out


def exact_statistics(f, force_limit, activation_force, dt, cfg: StatisticsConfig) -> dict:
    """The hard-threshold version of :func:`soft_statistics` for one run (NumPy, f (T,) the
    arc force with the hard on-arc indicator); ``above`` is 0/1. Transients never ended are
    censored at the horizon, as :mod:`jaxslide.metrics` does."""
    f = np.asarray(f, float)
    t_len = f.size
    hits = np.flatnonzero(f > activation_force)
    onset = int(hits[0]) if hits.size else 0
    contact = (f > cfg.contact_force) & (np.arange(t_len) >= onset)
    hold = int(round(cfg.hold / dt))
    in_band = (np.abs(f - force_limit) < cfg.band) & (np.arange(t_len) >= onset)
    run = np.convolve(in_band.astype(int), np.ones(hold, int), "valid")  # run[t]: [t, t+hold)
    starts = np.flatnonzero(run == hold)
    settle_at = int(starts[0]) if starts.size else t_len
    peak_at = onset + int(np.argmax(f[onset:]))
    below = np.flatnonzero(f[peak_at + 1:] < force_limit + cfg.band)
    return_at = peak_at + 1 + int(below[0]) if below.size else t_len
    out = {"peak": float(f.max()), "above": float(f.max() > cfg.peak_threshold)}
    for name, at in (("settle", settle_at), ("return", return_at)):
        out[f"transient_{name}"] = dt * (at - onset)
        phase = contact & (np.arange(t_len) >= at)
        phase = phase if phase.any() else contact
        vals = f[phase] if phase.any() else np.zeros(1)
        out[f"mean_{name}"], out[f"var_{name}"] = float(vals.mean()), float(vals.var())
    return out


@pytree_dataclass
class Targets:
    """The paper's numbers the fit aims at and their σ (traced: a synthetic target set can
    replace them without recompiling). Shapes: (S,) over :data:`PAPER_SPEEDS`.

    mean, mean_sigma: Table II's sliding force and its ± [N]
    std, std_sigma: Table II's ± and the standard error of a std from ``std_samples`` runs [N]
    transient_low, transient_low_sigma: pooled transient over the low speeds [s]
    transient_high, transient_high_sigma: at the highest speed [s]
    peak_fraction, peak_sigma: one-sided: at least this fraction of runs above the threshold
    recovery_time, recovery_sigma: one-sided: mean recovery (``return``) time at most this [s]
    """

    mean: jnp.ndarray
    mean_sigma: jnp.ndarray
    std: jnp.ndarray
    std_sigma: jnp.ndarray
    transient_low: jnp.ndarray
    transient_low_sigma: jnp.ndarray
    transient_high: jnp.ndarray
    transient_high_sigma: jnp.ndarray
    peak_fraction: jnp.ndarray
    peak_sigma: jnp.ndarray
    recovery_time: jnp.ndarray
    recovery_sigma: jnp.ndarray


def paper_targets(std_samples: int = 5, peak_fraction: float = 0.6, peak_sigma: float = 0.2,
                  recovery_time: float = 1.0) -> Targets:
    """SPEC §9's numbers. The transient below 1 m/s is :data:`PAPER_TRANSIENT`'s (the paper's
    1.06 ± 0.46 s); the recovery's σ is that spread too."""
    mean = np.array([PAPER_TABLE_II[s][0] for s in PAPER_SPEEDS])
    std = np.array([PAPER_TABLE_II[s][1] for s in PAPER_SPEEDS])
    low, low_s = PAPER_TRANSIENT[PAPER_SPEEDS[0]]
    high, high_s = PAPER_TRANSIENT[PAPER_SPEEDS[-1]]
    f = lambda x: jnp.asarray(x, jnp.result_type(float))  # noqa: E731
    return Targets(mean=f(mean), mean_sigma=f(std), std=f(std),
                   std_sigma=f(std / math.sqrt(2.0 * (std_samples - 1))),
                   transient_low=f(low), transient_low_sigma=f(low_s), transient_high=f(high),
                   transient_high_sigma=f(high_s), peak_fraction=f(peak_fraction),
                   peak_sigma=f(peak_sigma), recovery_time=f(recovery_time),
                   recovery_sigma=f(low_s))


def target_names() -> tuple[str, ...]:
    """Names of the residuals, in :func:`residuals` order."""
    return (tuple(f"mean_force@{s}" for s in PAPER_SPEEDS)
            + tuple(f"std_force@{s}" for s in PAPER_SPEEDS)
            + ("transient_low", f"transient@{PAPER_SPEEDS[-1]}", "peak_above_150",
               "recovery_low"))


@dataclasses.dataclass(frozen=True)
class Design:
    """The static layout of the simulated batch: speed-major, ``repetitions`` per speed;
    the speeds whose runs pool into the low transient and into the recovery target."""

    repetitions: int
    low_speeds: tuple[float, ...] = (0.5, 0.75, 1.0)
    recovery_speeds: tuple[float, ...] = (0.5, 0.75)

    def mask(self, speeds) -> np.ndarray:
        """(S,) 1 for the paper speeds in ``speeds``."""
        return np.array([float(s in speeds) for s in PAPER_SPEEDS])


def pooled(stats: dict, design: Design, definition: str) -> dict:
    """Per-speed pooled statistics of one definition from per-run ones ((N,) each)."""
    r = design.repetitions
    by = lambda x: x.reshape(len(PAPER_SPEEDS), r)  # noqa: E731
    means = by(stats[f"mean_{definition}"])
    var = by(stats[f"var_{definition}"])
    transient = by(stats[f"transient_{definition}"]).mean(1)
    low = jnp.asarray(design.mask(design.low_speeds))
    rec = jnp.asarray(design.mask(design.recovery_speeds))
    return {
        "mean": means.mean(1),
        # Table II's spread: within-run and between-run variance (law of total variance).
        "std": jnp.sqrt(var.mean(1) + means.var(1) + 1e-9),
        "transient": transient,
        "transient_low": jnp.sum(low * transient) / jnp.sum(low),
        "transient_high": transient[-1],
        "peak": by(stats["peak"]).mean(1),
        "above": jnp.mean(stats["above"]),
        "recovery": jnp.sum(rec * by(stats["transient_return"]).mean(1)) / jnp.sum(rec),
    }


def residuals_from_pooled(p: dict, targets: Targets) -> jnp.ndarray:
    """The normalised residual vector (len(target_names()),) [σ units]."""
    return jnp.concatenate([
        (p["mean"] - targets.mean) / targets.mean_sigma,
        (p["std"] - targets.std) / targets.std_sigma,
        jnp.stack([
            (p["transient_low"] - targets.transient_low) / targets.transient_low_sigma,
            (p["transient_high"] - targets.transient_high) / targets.transient_high_sigma,
            jax.nn.relu(targets.peak_fraction - p["above"]) / targets.peak_sigma,
            jax.nn.relu(p["recovery"] - targets.recovery_time) / targets.recovery_sigma,
        ])])


@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything static about one fit: which parameters, the simulation, the statistics."""

    names: tuple[str, ...]
    design: Design
    sim: SimConfig
    stats: StatisticsConfig = StatisticsConfig()


def simulate_statistics(problem: Problem, u, params: SimParams, scenarios: Scenarios) -> dict:
    """Per-run soft statistics ((N,) each) at unit coordinates u (traceable)."""
    plant, scen = apply_values(values_from_unit(problem.names, u), params.plant, scenarios)
    result = simulate(params.replace(plant=plant), scen, problem.sim)
    g = params.controller.sliding
    f = arc_force(result.trajectory, smooth=False)
    stat = jax.vmap(lambda fi: soft_statistics(fi, g.force_limit, g.activation_force,
                                               params.controller.time_step, problem.stats))
    return stat(f)


def residuals(problem: Problem, u, params: SimParams, scenarios: Scenarios,
              targets: Targets) -> jnp.ndarray:
    """(len(DEFINITIONS), R) normalised residuals under each transient definition."""
    stats = simulate_statistics(problem, u, params, scenarios)
    return jnp.stack([residuals_from_pooled(pooled(stats, problem.design, d), targets)
                      for d in DEFINITIONS])


def loss(problem: Problem, z, params, scenarios, targets, definition_weight):
    """Σ r² of the definition selected by ``definition_weight`` (len(DEFINITIONS),) one-hot
    (traced: both definitions share one compiled function)."""
    r = residuals(problem, z_to_unit(z), params, scenarios, targets)
    return jnp.sum(definition_weight * jnp.sum(r * r, -1))


def exact_report(problem: Problem, u, params: SimParams, scenarios: Scenarios) -> dict:
    """Hard-threshold statistics at u: per run, and pooled per speed for each definition,
    plus the project's own metrics (``transient_time`` is the ``settle`` definition)."""
    plant, scen = apply_values(values_from_unit(problem.names, jnp.asarray(u)), params.plant,
                               scenarios)
    result = jax.device_get(simulate(params.replace(plant=plant), scen, problem.sim))
    g = params.controller.sliding
    f = np.asarray(arc_force(result.trajectory, smooth=False))
    runs = [exact_statistics(fi, float(g.force_limit), float(g.activation_force),
                             float(params.controller.time_step), problem.stats) for fi in f]
    stats = {k: np.array([r[k] for r in runs]) for k in runs[0]}
    out = {"runs": {k: v.tolist() for k, v in stats.items()},
           "metrics_transient_time": np.asarray(result.metrics.transient_time).tolist(),
           "metrics_mean_force": np.asarray(result.metrics.mean_force).tolist()}
    jstats = {k: jnp.asarray(v) for k, v in stats.items()}
    for d in DEFINITIONS:
        p = pooled(jstats, problem.design, d)
        out[d] = {k: np.asarray(v).tolist() for k, v in p.items()}
        r = problem.design.repetitions
        out[d]["transient_std"] = np.asarray(stats[f"transient_{d}"]).reshape(-1, r).std(1).tolist()
    return out


def jacobian(problem: Problem, u, params, scenarios, targets, definition: str):
    """(R, P) forward-mode Jacobian of the normalised residuals of ``definition`` with
    respect to the unit coordinates u (P,)."""
    k = DEFINITIONS.index(definition)
    return jax.jacfwd(lambda v: residuals(problem, v, params, scenarios, targets)[k])(u)


def identifiability(jac, u, names, scale_rcond: float = 1e-10) -> dict:
    """Singular values and right singular vectors of J (R, P), the Laplace/Fisher std of
    each parameter in unit coordinates ((JᵀJ)⁻¹, pseudo-inverse below ``scale_rcond`` of the
    largest singular value) and in its own units (d value / d u at the fit), and which are
    pinned: a unit std below 0.1 (a tenth of the plausible range) with its bound not active."""
    jac = np.asarray(jac, float)
    _, sv, vt = np.linalg.svd(jac, full_matrices=False)
    cov = np.linalg.pinv(jac.T @ jac, rcond=scale_rcond)
    std_u = np.sqrt(np.maximum(np.diag(cov), 0.0))
    rank_deficient = sv.size < len(names) or sv[-1] < scale_rcond * sv[0]
    out = {"singular_values": sv.tolist(),
           "right_singular_vectors": {f"v{i}": dict(zip(names, vt[i].tolist()))
                                      for i in range(vt.shape[0])},
           "parameters": {}}
    for i, n in enumerate(names):
        p = PARAMETERS[n]
        value = float(unit_to_value(p, float(u[i])))
        dvdu = value * math.log(p.high / p.low) if p.log else p.high - p.low
        at_bound = ("low" if u[i] < ACTIVE_BOUND else "high" if u[i] > 1 - ACTIVE_BOUND
                    else None)
        out["parameters"][n] = {
            "u": float(u[i]), "value": value, "unit": p.unit, "std_u": float(std_u[i]),
            "std": float(std_u[i] * dvdu), "active_bound": at_bound,
            "pinned": bool(std_u[i] < 0.1 and at_bound is None and not rank_deficient)}
    out["rank_deficient"] = bool(rank_deficient)
    return out


def sobol_units(count: int, dimension: int, seed: int = 0) -> np.ndarray:
    """(count, dimension) scrambled Sobol points in [0, 1) (the fit's starts)."""
    from scipy.stats import qmc

    return qmc.Sobol(dimension, scramble=True, seed=seed).random(count)


def nominal_units(names) -> np.ndarray:
    """(P,) unit coordinates of the hand-set plant, clipped into the ranges."""
    return np.clip([value_to_unit(PARAMETERS[n], PARAMETERS[n].nominal) for n in names],
                   0.0, 1.0)


def exact_residuals(exact: dict, targets: Targets) -> dict:
    """{definition: (R,) normalised residuals} of the hard statistics of :func:`exact_report`
    (the same formula as the fit's, :func:`residuals_from_pooled`)."""
    out = {}
    for d in DEFINITIONS:
        pooled_d = {k: jnp.asarray(v) for k, v in exact[d].items() if k != "transient_std"}
        out[d] = np.asarray(residuals_from_pooled(pooled_d, targets), float)
    return out


def exact_losses(problem: Problem, u, params: SimParams, scenarios: Scenarios,
                 targets: Targets) -> tuple[dict, dict]:
    """({definition: exact loss Σ r²}, the :func:`exact_report`) at u: one simulation serves
    both definitions. This, not the soft loss, is what the fit's selection ranks by: the
    surrogate can be far below it where runs sit at a threshold (a 1.25 m/s run whose force
    hovers at F_n ± band settles in the surrogate and never in the hard statistic)."""
    exact = exact_report(problem, u, params, scenarios)
    return {d: float(np.sum(r * r)) for d, r in exact_residuals(exact, targets).items()}, exact


def peak_summary(peaks, repetitions: int) -> dict:
    """Per paper speed, the distribution of the runs' peak arc force [N]: min, median, mean,
    max and the fraction above 150 N (the paper: "a peak collision force over 150 N in most
    cases"; it gives no upper figure)."""
    by = np.asarray(peaks, float).reshape(len(PAPER_SPEEDS), repetitions)
    return {str(s): {"min": float(row.min()), "median": float(np.median(row)),
                     "mean": float(row.mean()), "max": float(row.max()),
                     "above_150": float(np.mean(row > 150.0))}
            for s, row in zip(PAPER_SPEEDS, by)}


def select_best(candidates, definition: str, reference_loss: float | None = None) -> dict:
    """The candidate with the lowest EXACT loss of ``definition`` (each candidate a dict with
    ``exact_loss: {definition: float}``), as {"candidate", "fallback", "reason"}: where
    ``reference_loss`` (the hand-set plant's exact loss) is lower than the best candidate's,
    ``fallback`` is True: the caller keeps the hand-set plant and says so."""
    finite = [c for c in candidates if math.isfinite(c["exact_loss"][definition])]
    best = min(finite, key=lambda c: c["exact_loss"][definition]) if finite else None
    if best is None:
        return {"candidate": None, "fallback": True,
                "reason": "no candidate has a finite exact loss"}
    loss_b = best["exact_loss"][definition]
    if reference_loss is not None and reference_loss < loss_b:
        return {"candidate": best, "fallback": True,
                "reason": f"best fitted exact loss {loss_b:.3g} is worse than the hand-set "
                          f"plant's {reference_loss:.3g}"}
    return {"candidate": best, "fallback": False, "reason": None}
