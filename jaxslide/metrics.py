"""Per-scenario metrics of SPEC §7, accumulated online inside the simulation scan.

Online accumulation keeps memory independent of the horizon (no trajectory needs to be
stored for a tuning batch). Definitions, with f(t) the normal contact force on the sensed
bumper arc (what the paper's bumper measured; contacts on the rigid hull are reported
separately) sampled at the 200 Hz control rate:

- ``peak_force``: max f over the run [N].
- ``onset_time``: first t with f > F_a [s]; ``contacted`` says whether it happened.
- ``transient_time``: from onset until the start of the first window of ``hold`` seconds in
  which |f - F_n| < ``band`` at every sample [s]. If that never happens, ``settled`` is
  False and the transient is censored at the horizon (horizon - onset).
- Sliding (active-compliance) phase: samples at or after the settle time with f above
  ``contact_force``. ``mean_force``, ``std_force`` and ``force_error`` (mean of f - F_n)
  are over that phase; if the run never settled they are over all contact samples after the
  onset. ``sliding_time`` is the duration of that phase [s].
- ``time_above_quasi_static`` / ``impulse_above_quasi_static``: time [s] and impulse
  ∫ max(f_p - 130 N, 0) dt [N·s] above the ISO/TS 15066 lower-leg quasi-static limit, with
  f_p the whole force on each pedestrian (bumper and hull), summed over pedestrians; the
  same ``*_transient`` against the transient limit (260 N).
- ``sliding_time_above_quasi_static`` / ``sliding_impulse_above_quasi_static``: the same
  time [s] and impulse [N·s] of the arc force f above 130 N, over the sliding phase only:
  the samples at or after the settle time with f above ``contact_force`` (as for
  ``mean_force``). A run that never settles has no such phase; its phase is taken to start
  ``transient_allowance`` (0.5 s, the longest contact ISO/TS 15066 treats as transient)
  after the onset, so that a force held above the limit without ever settling counts.
  The impact itself is left to ``*_transient``.
- ``progress``: reduction of the distance from the planner's tracked point to the attractor
  [m]; ``time_to_goal``: first time within ``goal_radius`` (horizon if never) [s];
  ``reached_goal``; ``lateral_deviation``: max distance from the straight start–attractor
  line [m]; ``frozen_time``: time with |v| < ``frozen_speed`` before reaching the goal [s].
- ``secondary_collisions``: contact episodes (f_p > ``event_force``, separated by at least
  ``reconnect_gap`` without contact) beyond the first, over all pedestrians (a re-contact
  with pedestrian 0 counts too).
- ``bystander_collisions``: contact episodes, defined as for ``secondary_collisions``, with
  the bystanders, pedestrians 1..P-1 (pedestrian 0 is the one the scenario aims at): every
  episode counts, the first included, and none with pedestrian 0 does; 0 means no contact
  with a bystander above ``event_force`` [-].
- ``hull_contact_time``: time with more than ``event_force`` on the rigid hull [s];
  ``peak_hull_force``: the largest force on the hull [N].

Smooth surrogates, for gradient-based tuning (the metrics above that count time or episodes
are piecewise constant in the gains: their gradients are zero almost everywhere). With
σ the logistic function, w_f = ``force_width`` and w_v = ``speed_width``, and the arc force
f = Σ_p on_arc_p f_p taken with the smooth arc weight:

- ``soft_time_above_quasi_static``: Σ_p ∫ σ((f_p - 130 N) / w_f) dt [s];
- ``soft_out_of_band_time``: ∫ σ((f - contact_force) / w_f) σ((|f - F_n| - band) / w_f) dt,
  the time in contact with the force outside F_n ± band: transient plus any later excursions
  [s] (|·| smoothed as √(x² + w_f²));
- ``soft_frozen_time``: ∫ (1 - arrived) σ((frozen_speed - |v|) / w_v) dt [s];
- ``hull_impulse``: ∫ Σ_p (1 - on_arc_p) f_p dt, force on the unsensed hull [N·s];
- ``bystander_impulse``: ∫ Σ_{p ≥ 1} f_p dt, force on the bystanders (pedestrian 0 is the
  one the scenario aims at) [N·s].
- ``soft_sliding_time``: ∫ c(t) dt with c = σ((f - contact_force) / w_f) σ((band - |f - F_n|)
  / w_f), the time in contact with the force inside F_n ± band: the sliding phase [s];
- ``soft_force_rms``: √(∫ c (f - F_n)² dt / (∫ c dt + ``SLIDING_TIME_FLOOR``)), the RMS force
  tracking error over that phase [N]. Unlike ``force_error`` and ``std_force``, whose phase
  starts at a discrete settle event (so that they jump where a gain change moves that event,
  e.g. at F_n = band, where zero force enters the band), it is continuous in the gains.

Smooth statistics, the smooth counterparts of the statistics of the settle window and the
sliding phase (``smooth_<name>`` of ``<name>``, :data:`SMOOTH_COUNTERPARTS`). The exact ones
start their phase at a discrete event (the first full ``hold`` window in band), so that
their derivative holds the phase's start fixed while any finite change of a gain moves it.
Here every event of the exact definition is replaced by a logistic weight of the quantity it
thresholds, and the settle event by a smooth one built from them, so that the phase's start
moves with the gains; every indicator is a product or running maximum of logistic weights.
With σ the logistic function, w = ``smooth_force_width``, w_c = ``smooth_contact_width``,
w_h = ``smooth_hold_width`` / dt [samples], H = hold / dt, A = transient_allowance / dt and f
the arc force (below), at sample k:

- onset o_k = max(o_{k-1}, σ((f - F_a) / w)) and samples since onset e_k = e_{k-1} + o_k;
- in contact c_k = σ((f - contact_force) / w_c); in band
  b_k = o_k σ((band - |f - F_n|) / w + log H) (|·| smoothed as √(x² + w²); the shift log H
  puts the soft run's limit b / (1 - b) at H where f is held at the band's edge, so that the
  soft settle happens where the exact one does, not w log H inside the band);
- run r_k = b_k (r_{k-1} + 1), the soft count of consecutive in-band samples, with the run's
  sums of u = (1, f, f², σ((f - 130 N) / w), max(f - 130 N, 0)) kept the same way;
- settled s_k = max(s_{k-1}, σ((r_k - H + ½) / w_h)): how far the settle event has happened;
- sliding phase Σ_k (s_k - s_{k-1}) · (the run's sums of u) + s_{k-1} c_k u_k (the window
  joins the phase as it settles, as in the exact definition), and, for a run that does not
  settle, Σ_k o_k c_k u_k (the contact samples after the onset) and, for the exceedance,
  Σ_k σ((e_k - A - ½) / w_h) c_k u_k; the final s_T mixes them: stats = s_T phase +
  (1 - s_T) fallback.

From these, exactly as the exact statistics are made from their sums:
``smooth_mean_force``, ``smooth_std_force``, ``smooth_force_error`` [N],
``smooth_sliding_time`` [s], ``smooth_sliding_time_above_quasi_static`` [s],
``smooth_sliding_impulse_above_quasi_static`` [N·s] and ``smooth_transient_time`` =
dt (Σ_k o_k (1 - s_k) - (H - 1) s_T) [s] (from the onset to the start of the window).

Their temperature τ is the common scale of these widths (:meth:`MetricConfig.at_temperature`;
τ = 1 is MetricConfig's defaults). It is not the controller's temperature, which smooths the
dynamics (smooth mode): τ smooths only the statistic of a given trajectory. As τ → 0 each
weight tends to its exact indicator and each smooth statistic to its exact counterpart, on
any trajectory on which no sample sits exactly on a threshold (tests/test_metrics.py). The
force f of the smooth statistics is Σ_p a_p f_p with a_p a sharpened arc weight,
σ((on_arc_p - ½) / ``smooth_arc_width``) rescaled to [0, 1], which tends to the exact
statistics' on_arc_p > ½ (pedestrians slide off the sensed arc at ±π/2 during the slide, so
the model's own smooth edge on_arc would not converge).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from jaxslide.model.params import ISO_LOWER_LEG_QUASI_STATIC_LIMIT, ISO_LOWER_LEG_TRANSIENT_LIMIT
from jaxslide.pytree import pytree_dataclass


@dataclasses.dataclass(frozen=True)
class MetricConfig:
    """Thresholds of the metric definitions (static)."""

    band: float = 20.0  # [N] transient ends when |f - F_n| < band ...
    hold: float = 0.2  # [s] ... for this long
    contact_force: float = 2.0  # [N] in contact (sliding-phase samples)
    event_force: float = 5.0  # [N] contact episodes and hull contact
    reconnect_gap: float = 0.25  # [s] separation that makes a new contact episode
    quasi_static_limit: float = ISO_LOWER_LEG_QUASI_STATIC_LIMIT  # [N]
    transient_limit: float = ISO_LOWER_LEG_TRANSIENT_LIMIT  # [N]
    transient_allowance: float = 0.5  # [s] sliding phase of an unsettled run starts this late
    frozen_speed: float = 0.05  # [m/s]
    goal_radius: float = 0.15  # [m]
    force_width: float = 5.0  # [N] width of the smooth surrogates' force thresholds
    speed_width: float = 0.02  # [m/s] width of the smooth frozen-speed threshold
    smooth_force_width: float = 1.0  # [N] the smooth statistics' onset, band and 130 N widths
    smooth_contact_width: float = 0.25  # [N] their in-contact (contact_force) width
    smooth_hold_width: float = 0.01  # [s] their width of the hold (and allowance) thresholds
    smooth_arc_width: float = 0.03  # [-] their width of the on-arc threshold (on_arc > 0.5)

    def at_temperature(self, temperature: float) -> "MetricConfig":
        """This config with every smooth width (the soft surrogates' force_width and
        speed_width, the smooth statistics' smooth_*_width) multiplied by ``temperature``
        τ > 0: the temperature of the smooth metrics (τ → 0: the exact indicators)."""
        if not temperature > 0.0:
            raise ValueError(f"metric temperature = {temperature} must be above 0")
        return dataclasses.replace(
            self, force_width=self.force_width * temperature,
            speed_width=self.speed_width * temperature,
            smooth_force_width=self.smooth_force_width * temperature,
            smooth_contact_width=self.smooth_contact_width * temperature,
            smooth_hold_width=self.smooth_hold_width * temperature,
            smooth_arc_width=self.smooth_arc_width * temperature)


@pytree_dataclass
class MetricState:
    """Running accumulators for one scenario (all scalars unless noted)."""

    peak: jnp.ndarray
    contacted: jnp.ndarray
    onset_time: jnp.ndarray
    run: jnp.ndarray  # consecutive in-band samples since onset
    run_sum: jnp.ndarray
    run_sumsq: jnp.ndarray
    settled: jnp.ndarray
    settle_time: jnp.ndarray
    phase: jnp.ndarray  # (3,) count, sum, sum of squares over the sliding phase
    contact: jnp.ndarray  # (3,) the same over all contact samples after onset
    iso: jnp.ndarray  # (len(ISO_INTEGRALS),) the ISO exposure integrals, by name there
    sliding_iso: jnp.ndarray  # (6,) samples and Σ excess of f above 130 N: in the current
    #   in-band run, in the sliding phase, and after onset + transient_allowance
    frozen_time: jnp.ndarray
    arrived: jnp.ndarray
    arrival_time: jnp.ndarray
    start: jnp.ndarray  # (2,) tracked point at t = 0
    lateral: jnp.ndarray
    last_distance: jnp.ndarray
    gap: jnp.ndarray  # (P,) time since pedestrian p was last in contact [s]
    episodes: jnp.ndarray  # (P,) contact episodes with pedestrian p so far [-]
    hull_time: jnp.ndarray
    hull_peak: jnp.ndarray
    soft: jnp.ndarray  # (len(SOFT_INTEGRALS),) the smooth surrogates' integrals, by name there
    # The smooth statistics' accumulators (module doc), u = (1, f, f², above 130 N, excess):
    smooth_onset: jnp.ndarray  # (3,) o_k, e_k [samples], soft transient [samples]
    smooth_run: jnp.ndarray  # (6,) r_k, and Σ u over the soft run
    smooth_settled: jnp.ndarray  # () s_k
    smooth_phase: jnp.ndarray  # (5,) Σ u over the soft sliding phase
    smooth_contact: jnp.ndarray  # (5,) Σ u over the fallback phase of a run that never
    #   settles: (1, f, f²) of the contact samples after the onset, (above, excess) of those
    #   transient_allowance after it

    def integral(self, name: str) -> jnp.ndarray:
        """The accumulated integral ``name`` of ISO_INTEGRALS or SOFT_INTEGRALS."""
        if name in ISO_INTEGRALS:
            return self.iso[ISO_INTEGRALS.index(name)]
        return self.soft[SOFT_INTEGRALS.index(name)]


#: The time integrals ∫ rate dt that MetricState accumulates, by name: the rate of each is
#: given by name in :func:`update_metric_state`, and an integral named like a Metrics field
#: is that metric as it stands (adding one: a name here, its rate, and the Metrics field).
#: They are stored as two vectors, in these orders: the XLA CPU fusion of one vector update
#: per group is what fixes the float32 rounding of these sums (separate scalar carries
#: round some of them 1 ulp differently in smooth mode).
ISO_INTEGRALS = ("time_above_quasi_static", "impulse_above_quasi_static",
                 "time_above_transient", "impulse_above_transient")
SURROGATE_NAMES = ("soft_time_above_quasi_static", "soft_out_of_band_time", "soft_frozen_time",
                   "hull_impulse", "bystander_impulse", "soft_sliding_time")
#: The surrogates, then ∫ c (f - F_n)² dt [N²·s] (the numerator of soft_force_rms).
SOFT_INTEGRALS = SURROGATE_NAMES + ("soft_squared_force_error",)
#: Added to the soft sliding time in the RMS's denominator: bounded without contact [s].
SLIDING_TIME_FLOOR = 0.05
#: soft_force_rms is at least this [N] (its square root stays differentiable without contact).
RMS_FLOOR = 1e-3


def metric_field(unit: str = "", *, piecewise_constant: bool = False,
                 indicator: bool = False, smooth_of: str | None = None) -> Any:
    """A field of :class:`Metrics` with its metadata: the ``unit`` of the value ("-" for a
    count), ``indicator`` for a boolean (no unit and no derivative), ``piecewise_constant``
    for a metric that counts control periods or picks a sample time, so that its derivative
    with respect to the gains is zero almost everywhere (the sensitivity study shows a secant
    for those), and ``smooth_of``: the exact metric that this smooth statistic converges to
    as the temperature goes to 0."""
    return dataclasses.field(metadata={"unit": "" if indicator else unit,
                                       "indicator": indicator,
                                       "piecewise_constant": piecewise_constant,
                                       "smooth_of": smooth_of})


@pytree_dataclass
class Metrics:
    """SPEC §7 metrics of each scenario; every field has the batch shape (N,) (see module doc).

    Each field's metadata (:func:`metric_field`) says its unit, whether it is a boolean
    indicator, and whether it is piecewise constant in the gains; the tables below
    (METRIC_UNITS, INDICATOR_METRICS, PIECEWISE_CONSTANT_METRICS) are read from it.
    """

    peak_force: jnp.ndarray = metric_field("N")
    contacted: jnp.ndarray = metric_field(indicator=True)
    onset_time: jnp.ndarray = metric_field("s", piecewise_constant=True)
    transient_time: jnp.ndarray = metric_field("s", piecewise_constant=True)
    settled: jnp.ndarray = metric_field(indicator=True)
    mean_force: jnp.ndarray = metric_field("N")
    std_force: jnp.ndarray = metric_field("N")
    force_error: jnp.ndarray = metric_field("N")
    sliding_time: jnp.ndarray = metric_field("s", piecewise_constant=True)
    time_above_quasi_static: jnp.ndarray = metric_field("s", piecewise_constant=True)
    impulse_above_quasi_static: jnp.ndarray = metric_field("N·s")
    time_above_transient: jnp.ndarray = metric_field("s", piecewise_constant=True)
    impulse_above_transient: jnp.ndarray = metric_field("N·s")
    sliding_time_above_quasi_static: jnp.ndarray = metric_field("s", piecewise_constant=True)
    sliding_impulse_above_quasi_static: jnp.ndarray = metric_field("N·s")
    progress: jnp.ndarray = metric_field("m")
    time_to_goal: jnp.ndarray = metric_field("s", piecewise_constant=True)
    reached_goal: jnp.ndarray = metric_field(indicator=True)
    lateral_deviation: jnp.ndarray = metric_field("m")
    frozen_time: jnp.ndarray = metric_field("s", piecewise_constant=True)
    secondary_collisions: jnp.ndarray = metric_field("-", piecewise_constant=True)
    bystander_collisions: jnp.ndarray = metric_field("-", piecewise_constant=True)
    hull_contact_time: jnp.ndarray = metric_field("s", piecewise_constant=True)
    peak_hull_force: jnp.ndarray = metric_field("N")
    soft_time_above_quasi_static: jnp.ndarray = metric_field("s")
    soft_out_of_band_time: jnp.ndarray = metric_field("s")
    soft_frozen_time: jnp.ndarray = metric_field("s")
    hull_impulse: jnp.ndarray = metric_field("N·s")
    bystander_impulse: jnp.ndarray = metric_field("N·s")
    soft_sliding_time: jnp.ndarray = metric_field("s")
    soft_force_rms: jnp.ndarray = metric_field("N")
    smooth_transient_time: jnp.ndarray = metric_field("s", smooth_of="transient_time")
    smooth_mean_force: jnp.ndarray = metric_field("N", smooth_of="mean_force")
    smooth_std_force: jnp.ndarray = metric_field("N", smooth_of="std_force")
    smooth_force_error: jnp.ndarray = metric_field("N", smooth_of="force_error")
    smooth_sliding_time: jnp.ndarray = metric_field("s", smooth_of="sliding_time")
    smooth_sliding_time_above_quasi_static: jnp.ndarray = metric_field(
        "s", smooth_of="sliding_time_above_quasi_static")
    smooth_sliding_impulse_above_quasi_static: jnp.ndarray = metric_field(
        "N·s", smooth_of="sliding_impulse_above_quasi_static")


METRIC_NAMES = tuple(f.name for f in dataclasses.fields(Metrics))
#: Unit of each metric, from its field metadata.
METRIC_UNITS = {f.name: f.metadata["unit"] for f in dataclasses.fields(Metrics)}
#: The boolean indicators of Metrics (no derivative), in METRIC_NAMES order.
INDICATOR_METRICS = tuple(f.name for f in dataclasses.fields(Metrics) if f.metadata["indicator"])
#: Metrics that count samples or select a sample time: derivative 0 almost everywhere.
PIECEWISE_CONSTANT_METRICS = tuple(f.name for f in dataclasses.fields(Metrics)
                                   if f.metadata["piecewise_constant"])
#: Exact statistic → its smooth counterpart (the smooth statistics of the module doc).
SMOOTH_COUNTERPARTS = {f.metadata["smooth_of"]: f.name for f in dataclasses.fields(Metrics)
                       if f.metadata["smooth_of"]}


def init_metric_state(point, attractor, n_pedestrians: int) -> MetricState:
    z = jnp.zeros((), point.dtype)
    return MetricState(
        peak=z, contacted=z, onset_time=z, run=z, run_sum=z, run_sumsq=z, settled=z,
        settle_time=z, phase=jnp.zeros(3, point.dtype), contact=jnp.zeros(3, point.dtype),
        iso=jnp.zeros(len(ISO_INTEGRALS), point.dtype),
        sliding_iso=jnp.zeros(6, point.dtype), frozen_time=z, arrived=z,
        arrival_time=z,
        start=point, lateral=z, last_distance=jnp.linalg.norm(attractor - point),
        gap=jnp.full((n_pedestrians,), 1e3, point.dtype),
        episodes=jnp.zeros((n_pedestrians,), point.dtype), hull_time=z, hull_peak=z,
        soft=jnp.zeros(len(SOFT_INTEGRALS), point.dtype),
        smooth_onset=jnp.zeros(3, point.dtype), smooth_run=jnp.zeros(6, point.dtype),
        smooth_settled=z, smooth_phase=jnp.zeros(5, point.dtype),
        smooth_contact=jnp.zeros(5, point.dtype))


def update_metric_state(cfg: MetricConfig, m: MetricState, *, time, dt, force_limit,
                        activation_force, ped_forces, on_arc, speed, point,
                        attractor) -> MetricState:
    """Fold one control-period sample into the accumulators.

    ped_forces: (P,) normal force per pedestrian [N];  on_arc: (P,) weight of the bumper arc
        (a contact counts as on the bumper where it is above 0.5, else as on the hull)
    speed: () robot forward speed [m/s];  point, attractor: (2,) tracked point and goal [m]
    """
    on_bumper = on_arc > 0.5
    f = jnp.sum(jnp.where(on_bumper, ped_forces, 0.0))
    hull_force = jnp.sum(jnp.where(on_bumper, 0.0, ped_forces))
    onset_now = (f > activation_force) & (m.contacted < 0.5)
    contacted = jnp.maximum(m.contacted, onset_now.astype(f.dtype))
    onset_time = jnp.where(onset_now, time, m.onset_time)
    after_onset = contacted > 0.5
    in_band = after_onset & (jnp.abs(f - force_limit) < cfg.band)
    run = jnp.where(in_band, m.run + 1.0, 0.0)
    run_sum = jnp.where(in_band, m.run_sum + f, 0.0)
    run_sumsq = jnp.where(in_band, m.run_sumsq + f * f, 0.0)
    hold_steps = jnp.round(cfg.hold / dt)
    settle_now = (m.settled < 0.5) & (run >= hold_steps)
    settle_time = jnp.where(settle_now, time - (hold_steps - 1.0) * dt, m.settle_time)
    in_contact = f > cfg.contact_force
    sample = jnp.stack([jnp.ones_like(f), f, f * f])
    phase = m.phase + jnp.where(settle_now, jnp.stack([run, run_sum, run_sumsq]), 0.0)
    phase = phase + jnp.where((m.settled > 0.5) & in_contact, sample, 0.0)
    settled = jnp.maximum(m.settled, settle_now.astype(f.dtype))
    contact = m.contact + jnp.where(after_onset & in_contact, sample, 0.0)
    iso_rates = {
        "time_above_quasi_static": jnp.sum(ped_forces > cfg.quasi_static_limit).astype(f.dtype),
        "impulse_above_quasi_static": jnp.sum(jnp.maximum(ped_forces - cfg.quasi_static_limit,
                                                          0.0)),
        "time_above_transient": jnp.sum(ped_forces > cfg.transient_limit).astype(f.dtype),
        "impulse_above_transient": jnp.sum(jnp.maximum(ped_forces - cfg.transient_limit, 0.0)),
    }
    iso = m.iso + dt * jnp.stack([iso_rates[name] for name in ISO_INTEGRALS])
    # Sliding-phase exceedance of f, kept like phase: the in-band run's share joins the
    # phase when it turns out to be the settle window.
    above = jnp.stack([(f > cfg.quasi_static_limit).astype(f.dtype),
                       jnp.maximum(f - cfg.quasi_static_limit, 0.0)])
    run_above = jnp.where(in_band, m.sliding_iso[0:2] + above, 0.0)
    phase_above = (m.sliding_iso[2:4] + jnp.where(settle_now, run_above, 0.0)
                   + jnp.where((m.settled > 0.5) & in_contact, above, 0.0))
    late = after_onset & in_contact & (time - onset_time >= cfg.transient_allowance - 0.5 * dt)
    late_above = m.sliding_iso[4:6] + jnp.where(late, above, 0.0)
    sliding_iso = jnp.concatenate([run_above, phase_above, late_above])

    distance = jnp.linalg.norm(attractor - point)
    arrive_now = (distance < cfg.goal_radius) & (m.arrived < 0.5)
    frozen = (jnp.abs(speed) < cfg.frozen_speed) & (m.arrived < 0.5) & ~arrive_now
    line = attractor - m.start
    line = line / jnp.maximum(jnp.linalg.norm(line), 1e-9)
    lateral = jnp.abs(line[0] * (point - m.start)[1] - line[1] * (point - m.start)[0])

    touching = ped_forces > cfg.event_force
    new_episode = touching & (m.gap > cfg.reconnect_gap)

    wf, wv = cfg.force_width, cfg.speed_width
    f_arc = jnp.sum(on_arc * ped_forces)
    error = jnp.sqrt((f_arc - force_limit) ** 2 + wf * wf)
    bystanders = jnp.arange(ped_forces.shape[0]) >= 1
    touching_arc = jax.nn.sigmoid((f_arc - cfg.contact_force) / wf)
    sliding = touching_arc * jax.nn.sigmoid((cfg.band - error) / wf)
    soft_rates = {
        "soft_time_above_quasi_static": jnp.sum(
            jax.nn.sigmoid((ped_forces - cfg.quasi_static_limit) / wf)),
        "soft_out_of_band_time": touching_arc * jax.nn.sigmoid((error - cfg.band) / wf),
        "soft_frozen_time": (1.0 - m.arrived)
                            * jax.nn.sigmoid((cfg.frozen_speed - jnp.abs(speed)) / wv),
        "hull_impulse": jnp.sum((1.0 - on_arc) * ped_forces),
        "bystander_impulse": jnp.sum(jnp.where(bystanders, ped_forces, 0.0)),
        "soft_sliding_time": sliding,
        "soft_squared_force_error": sliding * (f_arc - force_limit) ** 2,
    }
    smooth = _update_smooth_statistics(
        cfg, m, dt=dt, f=jnp.sum(_arc_weight(on_arc, cfg.smooth_arc_width) * ped_forces),
        force_limit=force_limit, activation_force=activation_force)
    return MetricState(
        peak=jnp.maximum(m.peak, f), contacted=contacted, onset_time=onset_time, run=run,
        run_sum=run_sum, run_sumsq=run_sumsq, settled=settled, settle_time=settle_time,
        phase=phase, contact=contact, iso=iso, sliding_iso=sliding_iso,
        frozen_time=m.frozen_time + dt * frozen.astype(f.dtype),
        arrived=jnp.maximum(m.arrived, arrive_now.astype(f.dtype)),
        arrival_time=jnp.where(arrive_now, time, m.arrival_time), start=m.start,
        lateral=jnp.maximum(m.lateral, lateral), last_distance=distance,
        gap=jnp.where(touching, 0.0, m.gap + dt),
        episodes=m.episodes + new_episode.astype(f.dtype),
        hull_time=m.hull_time + dt * (hull_force > cfg.event_force).astype(f.dtype),
        hull_peak=jnp.maximum(m.hull_peak, hull_force),
        soft=m.soft + dt * jnp.stack([soft_rates[name] for name in SOFT_INTEGRALS]),
        **smooth)


def _arc_weight(on_arc, width):
    """The smooth statistics' weight of the sensed arc: σ((on_arc - ½) / width), rescaled to
    be 0 at on_arc = 0 and 1 at on_arc = 1; the exact statistics' on_arc > 0.5 as width → 0.
    Sharper than on_arc itself, whose edge (the model's ARC_EDGE_WIDTH) the exact statistics
    cut at ½: contacts cross it as the pedestrian slides off the arc."""
    lo = jax.nn.sigmoid(-0.5 / width)
    return (jax.nn.sigmoid((on_arc - 0.5) / width) - lo) / (1.0 - 2.0 * lo)


def _update_smooth_statistics(cfg: MetricConfig, m: MetricState, *, dt, f, force_limit,
                              activation_force) -> dict:
    """The smooth statistics' accumulators after one sample of the arc force f [N] (the
    recursions of the module doc; field layout in :class:`MetricState`)."""
    w, wc = cfg.smooth_force_width, cfg.smooth_contact_width
    wh = cfg.smooth_hold_width / dt  # [samples]
    hold_steps = jnp.round(cfg.hold / dt)
    allowance_steps = jnp.round(cfg.transient_allowance / dt)
    onset = jnp.maximum(m.smooth_onset[0], jax.nn.sigmoid((f - activation_force) / w))
    since_onset = m.smooth_onset[1] + onset
    in_contact = jax.nn.sigmoid((f - cfg.contact_force) / wc)
    error = jnp.sqrt((f - force_limit) ** 2 + w * w)
    # Shifted by log H: a force held at the band's edge has the run's limit b / (1 - b) = H,
    # so that it just settles there, as in the exact definition (unshifted, the run of a
    # force held d inside the edge tops out at e^(d / w) samples: a hold needs d > w log H).
    in_band = onset * jax.nn.sigmoid((cfg.band - error) / w + jnp.log(hold_steps))
    u = jnp.stack([jnp.ones_like(f), f, f * f,
                   jax.nn.sigmoid((f - cfg.quasi_static_limit) / w),
                   jnp.maximum(f - cfg.quasi_static_limit, 0.0)])
    run = in_band * (m.smooth_run + jnp.concatenate([jnp.ones_like(f)[None], u]))
    settled = jnp.maximum(m.smooth_settled,
                          jax.nn.sigmoid((run[0] - hold_steps + 0.5) / wh))
    phase = (m.smooth_phase + (settled - m.smooth_settled) * run[1:]
             + m.smooth_settled * in_contact * u)
    late = jax.nn.sigmoid((since_onset - allowance_steps - 0.5) / wh)
    fallback = jnp.concatenate([onset * u[:3], late * u[3:]])
    return dict(
        # Σ o_k (1 - s_k) - (H - 1) s_k: the window's own H - 1 samples before the settle
        # sample are taken off as it settles (the transient ends at the window's start).
        smooth_onset=jnp.stack([onset, since_onset, m.smooth_onset[2] + onset * (1.0 - settled)
                                - (hold_steps - 1.0) * (settled - m.smooth_settled)]),
        smooth_run=run, smooth_settled=settled, smooth_phase=phase,
        smooth_contact=m.smooth_contact + in_contact * fallback)


def _moments(stats):
    count = jnp.maximum(stats[0], 1.0)
    mean = stats[1] / count
    var = jnp.maximum(stats[2] / count - mean * mean, 0.0)
    return mean, jnp.sqrt(var + 1e-12) * (stats[0] > 1)


def _smooth_metrics(m: MetricState, *, dt, force_limit) -> dict:
    """The smooth statistics from their accumulators, made as the exact ones are from
    theirs (the exact steps count > 0, count > 1 as clip(count, 0, 1), clip(count - 1, 0, 1):
    equal at whole counts, continuous between)."""
    s = m.smooth_settled
    stats = s * m.smooth_phase + (1.0 - s) * m.smooth_contact
    count = stats[0]
    mean = stats[1] / jnp.maximum(count, 1.0)
    var = jnp.maximum(stats[2] / jnp.maximum(count, 1.0) - mean * mean, 0.0)
    return dict(
        smooth_mean_force=mean,
        smooth_std_force=jnp.sqrt(var + 1e-12) * jnp.clip(count - 1.0, 0.0, 1.0),
        smooth_force_error=mean - force_limit * jnp.clip(count, 0.0, 1.0),
        smooth_sliding_time=count * dt,
        smooth_sliding_time_above_quasi_static=stats[3] * dt,
        smooth_sliding_impulse_above_quasi_static=stats[4] * dt,
        smooth_transient_time=m.smooth_onset[2] * dt)


def finalize_metrics(m: MetricState, *, horizon, dt, force_limit, attractor) -> Metrics:
    """Turn the accumulators of one scenario into :class:`Metrics` (scalars)."""
    settled = m.settled > 0.5
    stats = jnp.where(settled, m.phase, m.contact)
    mean, std = _moments(stats)
    contacted = m.contacted > 0.5
    transient = jnp.where(settled, m.settle_time - m.onset_time, horizon - m.onset_time)
    total = jnp.sum(m.episodes)
    start_distance = jnp.linalg.norm(attractor - m.start)
    zero = jnp.zeros_like(mean)
    sliding_above = jnp.where(settled, m.sliding_iso[2:4], m.sliding_iso[4:6])
    return Metrics(
        peak_force=m.peak, contacted=contacted,
        onset_time=jnp.where(contacted, m.onset_time, horizon),
        transient_time=jnp.where(contacted, transient, zero), settled=settled & contacted,
        mean_force=mean, std_force=std,
        force_error=jnp.where(stats[0] > 0, mean - force_limit, zero),
        sliding_time=stats[0] * dt,
        progress=start_distance - m.last_distance,
        time_to_goal=jnp.where(m.arrived > 0.5, m.arrival_time, horizon),
        reached_goal=m.arrived > 0.5, lateral_deviation=m.lateral, frozen_time=m.frozen_time,
        secondary_collisions=jnp.maximum(total - 1.0, 0.0),
        bystander_collisions=jnp.sum(m.episodes[1:]), hull_contact_time=m.hull_time,
        peak_hull_force=m.hull_peak,
        sliding_time_above_quasi_static=sliding_above[0] * dt,
        sliding_impulse_above_quasi_static=sliding_above[1] * dt,
        **_smooth_metrics(m, dt=dt, force_limit=force_limit),
        soft_force_rms=jnp.sqrt(jnp.maximum(
            m.integral("soft_squared_force_error")
            / (m.integral("soft_sliding_time") + SLIDING_TIME_FLOOR), RMS_FLOOR ** 2)),
        **{name: m.integral(name) for name in ISO_INTEGRALS + SURROGATE_NAMES})
