"""Online metrics (accumulated inside the scan) against a plain NumPy computation from the
recorded trajectory, with the definitions of jaxslide/metrics.py written out again."""

import numpy as np
import jax
import pytest
import jax.numpy as jnp

from jaxslide.metrics import (INDICATOR_METRICS, METRIC_NAMES, METRIC_UNITS,
                              PIECEWISE_CONSTANT_METRICS, RMS_FLOOR, SLIDING_TIME_FLOOR,
                              SMOOTH_COUNTERPARTS,
                              MetricConfig, finalize_metrics, init_metric_state,
                              update_metric_state)
from jaxslide.model.planar import ARC_EDGE_WIDTH, ARC_HALF_WIDTH
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
from jaxslide.experiments.paper_speeds import paper_speed_scenarios
from jaxslide.simulate import SimConfig, SimParams, simulate

#: The online metrics are float32 running sums over ≤ 1200 samples; the reference is float64.
#: Relative, and an absolute floor [N, s, m, N·s] for metrics near zero; both below one
#: 200 Hz sample (5 ms) of a time metric, so a threshold decided differently still fails.
METRIC_RTOL = 1e-4
METRIC_ATOL = 1e-3
#: std_force is √(Σf²/n - (Σf/n)²) from float32 running sums: with f ≈ 50 N over ~10³
#: samples, the sums' rounding (ulp 0.125 at Σf² ≈ 2·10⁶ N², √n of them) leaves ~0.01 N² in
#: the variance, whatever the std; compared as a variance [N²].
STD_VARIANCE_ATOL = 0.05


def reference_episodes(force, cfg: MetricConfig, dt=0.005) -> np.ndarray:
    """(P,) contact episodes per pedestrian of a (T, P) force record [N]: a sample above
    event_force starts one when the pedestrian has been out of contact for more than
    reconnect_gap."""
    episodes = np.zeros(force.shape[1], int)
    for p in range(force.shape[1]):
        gap = 1e3
        for k in range(force.shape[0]):
            touching = force[k, p] > cfg.event_force
            if touching and gap > cfg.reconnect_gap:
                episodes[p] += 1
            gap = 0.0 if touching else gap + dt
    return episodes


def reference_metrics(tr, i, attractor, cfg: MetricConfig, f_n=45.0, f_a=15.0, dt=0.005,
                      lookahead=0.3):
    force = np.asarray(tr.ped_force[i], np.float64)  # (T, P)
    angle = np.asarray(tr.contact_angle[i], np.float64)
    on_arc = 1.0 / (1.0 + np.exp(-(float(ARC_HALF_WIDTH) - np.abs(angle)) / ARC_EDGE_WIDTH))
    bumper = np.where(on_arc > 0.5, force, 0.0).sum(-1)
    hull = np.where(on_arc > 0.5, 0.0, force).sum(-1)
    T = bumper.size
    t = np.arange(T) * dt
    out = {"peak_force": bumper.max(), "peak_hull_force": hull.max(),
           "hull_contact_time": dt * np.sum(hull > cfg.event_force)}
    above = np.nonzero(bumper > f_a)[0]
    hold = int(round(cfg.hold / dt))
    mask_after = np.zeros(T, bool)
    settle = None
    if above.size:
        onset = above[0]
        out["onset_time"] = t[onset]
        mask_after[onset:] = True
        in_band = mask_after & (np.abs(bumper - f_n) < cfg.band)
        for k in range(onset, T - hold + 1):
            if in_band[k:k + hold].all():
                settle = k
                break
        out["transient_time"] = (t[settle] if settle is not None else T * dt) - t[onset]
        out["contacted"] = 1.0
        out["settled"] = float(settle is not None)
    else:
        out["onset_time"] = T * dt
        out["transient_time"] = 0.0
        out["contacted"] = out["settled"] = 0.0
    in_contact = bumper > cfg.contact_force
    if settle is not None:
        phase = in_contact & (np.arange(T) >= settle)
    else:
        phase = in_contact & mask_after
    vals = bumper[phase]
    out["mean_force"] = vals.mean() if vals.size else 0.0
    out["std_force"] = vals.std() if vals.size > 1 else 0.0
    out["force_error"] = vals.mean() - f_n if vals.size else 0.0
    out["sliding_time"] = dt * vals.size
    if settle is None and above.size:  # unsettled: the phase starts transient_allowance late
        late = np.arange(T) >= above[0] + int(round(cfg.transient_allowance / dt))
        phase = in_contact & late
    excess = np.where(phase, bumper - cfg.quasi_static_limit, 0.0)
    out["sliding_time_above_quasi_static"] = dt * np.sum(excess > 0)
    out["sliding_impulse_above_quasi_static"] = dt * np.sum(np.maximum(excess, 0.0))
    out["time_above_quasi_static"] = dt * np.sum(force > cfg.quasi_static_limit)
    out["impulse_above_quasi_static"] = dt * np.sum(np.maximum(force - cfg.quasi_static_limit, 0))
    out["time_above_transient"] = dt * np.sum(force > cfg.transient_limit)
    out["impulse_above_transient"] = dt * np.sum(np.maximum(force - cfg.transient_limit, 0))
    pose = np.asarray(tr.pose[i], np.float64)
    point = pose[:, :2] + lookahead * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], -1)
    dist = np.linalg.norm(attractor - point, axis=-1)
    arrived = np.nonzero(dist < cfg.goal_radius)[0]
    first = arrived[0] if arrived.size else T
    out["time_to_goal"] = t[first] if arrived.size else T * dt
    out["reached_goal"] = float(arrived.size > 0)
    out["progress"] = dist[0] - dist[-1]
    speed = np.asarray(tr.velocity[i, :, 0])
    out["frozen_time"] = dt * np.sum((np.abs(speed[:first]) < cfg.frozen_speed))
    line = (attractor - point[0]) / np.linalg.norm(attractor - point[0])
    rel = point - point[0]
    out["lateral_deviation"] = np.max(np.abs(line[0] * rel[:, 1] - line[1] * rel[:, 0]))
    episodes = reference_episodes(force, cfg, dt)
    out["secondary_collisions"] = max(episodes.sum() - 1, 0)
    out["bystander_collisions"] = episodes[1:].sum()

    # Smooth surrogates.
    sig = lambda x: 1.0 / (1.0 + np.exp(-x))
    wf, wv = cfg.force_width, cfg.speed_width
    f_arc = (on_arc * force).sum(-1)
    error = np.sqrt((f_arc - f_n) ** 2 + wf * wf)
    out["soft_time_above_quasi_static"] = dt * sig((force - cfg.quasi_static_limit) / wf).sum()
    out["soft_out_of_band_time"] = dt * np.sum(sig((f_arc - cfg.contact_force) / wf)
                                               * sig((error - cfg.band) / wf))
    not_arrived = np.arange(T) <= first  # the arrival sample itself still counts
    out["soft_frozen_time"] = dt * np.sum(not_arrived * sig((cfg.frozen_speed - np.abs(speed)) / wv))
    out["hull_impulse"] = dt * ((1.0 - on_arc) * force).sum()
    out["bystander_impulse"] = dt * force[:, 1:].sum()
    sliding = sig((f_arc - cfg.contact_force) / wf) * sig((cfg.band - error) / wf)
    out["soft_sliding_time"] = dt * sliding.sum()
    out["soft_force_rms"] = np.sqrt(max(dt * np.sum(sliding * (f_arc - f_n) ** 2)
                                    / (out["soft_sliding_time"] + SLIDING_TIME_FLOOR), RMS_FLOOR ** 2))
    out.update(reference_smooth_statistics(force, on_arc, cfg, f_n, f_a, dt))
    return out


def reference_smooth_statistics(force, on_arc, cfg: MetricConfig, f_n=45.0, f_a=15.0,
                                dt=0.005) -> dict:
    """The smooth statistics of jaxslide/metrics.py's module doc, from a (T, P) force record
    [N] and its (T, P) arc weights, written out sample by sample in float64."""
    sig = lambda x: 0.5 * (1.0 + np.tanh(0.5 * x))  # the logistic function, without overflow
    w, wc, wh = cfg.smooth_force_width, cfg.smooth_contact_width, cfg.smooth_hold_width / dt
    hold, allowance = round(cfg.hold / dt), round(cfg.transient_allowance / dt)
    lo = sig(-0.5 / cfg.smooth_arc_width)
    arc = (sig((on_arc - 0.5) / cfg.smooth_arc_width) - lo) / (1.0 - 2.0 * lo)
    onset = since = transient = settled = 0.0
    run, run_sums = 0.0, np.zeros(5)
    phase, fallback = np.zeros(5), np.zeros(5)
    for f in (arc * force).sum(-1):
        onset = max(onset, sig((f - f_a) / w))
        since += onset
        touching = sig((f - cfg.contact_force) / wc)
        band = onset * sig((cfg.band - np.hypot(f - f_n, w)) / w + np.log(hold))
        u = np.array([1.0, f, f * f, sig((f - cfg.quasi_static_limit) / w),
                      max(f - cfg.quasi_static_limit, 0.0)])
        run, run_sums = band * (run + 1.0), band * (run_sums + u)
        new = max(settled, sig((run - hold + 0.5) / wh))
        phase += (new - settled) * run_sums + settled * touching * u
        late = sig((since - allowance - 0.5) / wh)
        fallback += touching * np.concatenate([onset * u[:3], late * u[3:]])
        transient += onset * (1.0 - new) - (hold - 1.0) * (new - settled)
        settled = new
    stats = settled * phase + (1.0 - settled) * fallback
    count = max(stats[0], 1.0)
    mean = stats[1] / count
    std = np.sqrt(max(stats[2] / count - mean * mean, 0.0) + 1e-12) * np.clip(stats[0] - 1, 0, 1)
    return {"smooth_mean_force": mean, "smooth_std_force": std,
            "smooth_force_error": mean - f_n * np.clip(stats[0], 0.0, 1.0),
            "smooth_sliding_time": dt * stats[0],
            "smooth_sliding_time_above_quasi_static": dt * stats[3],
            "smooth_sliding_impulse_above_quasi_static": dt * stats[4],
            "smooth_transient_time": dt * transient}


#: Simulated time of the reference runs [s].
HORIZON = 6.0

#: What the reference scenarios must exercise, so that each compared metric is checked away
#: from its trivial value: name → predicate on one scenario's reference metrics; each must
#: hold for at least one scenario.
COVERAGE = {
    "no contact": lambda r: not r["contacted"],
    "settled": lambda r: r["settled"],
    "never settled": lambda r: r["contacted"] and not r["settled"],
    "above the quasi-static limit": lambda r: r["impulse_above_quasi_static"] > 0,
    "above the transient limit": lambda r: r["impulse_above_transient"] > 0,
    "above the quasi-static limit while sliding": (
        lambda r: r["sliding_impulse_above_quasi_static"] > 0),
    "in contact, below the transient limit": lambda r: (r["contacted"]
                                                         and r["time_above_transient"] == 0),
    "force above F_n": lambda r: r["force_error"] > 0,
    "force below F_n": lambda r: r["force_error"] < 0,
    "secondary collision": lambda r: r["secondary_collisions"] > 0,
    "bystander collision": lambda r: r["bystander_collisions"] > 0,
    "bystander hit": lambda r: r["bystander_impulse"] > 0,
    "hull contact": lambda r: r["hull_contact_time"] > 0,
    "reached the goal": lambda r: r["reached_goal"],
    "did not reach the goal": lambda r: not r["reached_goal"],
    "frozen": lambda r: r["frozen_time"] > 0,
    "smooth statistics settled": lambda r: r["smooth_sliding_time"] > 0.5 and r["settled"],
    "smooth statistics never settled": lambda r: (r["contacted"] and not r["settled"]
                                                   and r["smooth_transient_time"] > 0.5),
    "smooth exceedance while sliding": (
        lambda r: r["smooth_sliding_impulse_above_quasi_static"] > 0.1),
}


def test_online_metrics_match_the_offline_reference():
    """Every metric against the offline reference, on the paper's four speeds (with the sliding
    DS and without a controller) and on generated scenarios with bystanders (one of them moved
    onto the robot's path, 3.2 m ahead, so that it is hit), which between them cover each case
    of COVERAGE."""
    cfg = SimConfig(horizon=HORIZON, record=True)
    generated = generate_scenarios(ScenarioConfig(count=12, seed=5, bystanders=2))
    generated = generated.replace(ped_position=generated.ped_position.at[3, 1].set([3.2, 0.0]))
    paper = paper_speed_scenarios(repetitions=1, seed=2)
    # Without the sliding DS the robot keeps pushing: forces above 130 N long after the onset.
    pushing = SimParams().replace(controller=SimParams().controller.replace(kind="none"))
    runs = [(paper, SimParams()), (generated, SimParams()), (paper, pushing)]
    refs = []
    for sc, params in runs:
        res = jax.device_get(simulate(params, sc, cfg))
        for i in range(sc.size):
            ref = reference_metrics(res.trajectory, i, np.asarray(sc.attractor[i]), cfg.metrics)
            for key, value in ref.items():
                got = float(np.asarray(getattr(res.metrics, key))[i])
                if key in ("std_force", "smooth_std_force"):
                    np.testing.assert_allclose(got**2, value**2, rtol=2 * METRIC_RTOL,
                                               atol=STD_VARIANCE_ATOL,
                                               err_msg=f"scenario {i}: {key}²")
                    continue
                np.testing.assert_allclose(got, value, rtol=METRIC_RTOL, atol=METRIC_ATOL,
                                           err_msg=f"scenario {i}: {key}")
            refs.append(ref)
    assert set(refs[0]) == set(METRIC_NAMES), "the reference must define every metric"
    missing = [case for case, holds in COVERAGE.items() if not any(holds(r) for r in refs)]
    assert not missing, f"no reference scenario exercises: {missing}"


#: Control period of the hand-built force records [s] (the simulator's 200 Hz).
HAND_DT = 0.005


def hand_built_force_record():
    """(400, 3) force record [N] at HAND_DT, episodes by hand (reconnect_gap 0.25 s = 50
    samples): pedestrian 0 touched three times, 0.4 s apart (3 episodes, all re-contacts
    but the first); bystander 1 twice, 0.55 s apart, the second touch broken by a 25 ms dip
    that is no new episode (2); bystander 2 once at 20 N and once at 4 N, below event_force
    (1)."""
    force = np.zeros((400, 3))
    for start in (10, 100, 200):
        force[start:start + 10, 0] = 20.0
    force[30:40, 1] = force[150:160, 1] = force[165:170, 1] = 20.0
    force[250:260, 2] = 20.0
    force[300:310, 2] = 4.0
    return force


def online_metrics_of(force, cfg: MetricConfig, dt=HAND_DT, force_limit=45.0):
    """finalize_metrics of the online accumulators fed the (T, P) ``force`` record (all on the
    bumper arc, robot standing at the origin, attractor 5 m ahead; F_n = ``force_limit``,
    F_a = 15 N)."""
    point, attractor = jnp.zeros(2), jnp.array([5.0, 0.0])

    def step(m, inputs):
        k, f = inputs
        m = update_metric_state(cfg, m, time=k * dt, dt=dt, force_limit=force_limit,
                                activation_force=15.0, ped_forces=f, on_arc=jnp.ones_like(f),
                                speed=jnp.zeros(()), point=point, attractor=attractor)
        return m, None

    @jax.jit
    def run(force):
        m0 = init_metric_state(point, attractor, force.shape[1])
        m, _ = jax.lax.scan(step, m0, (jnp.arange(force.shape[0], dtype=force.dtype), force))
        return finalize_metrics(m, horizon=force.shape[0] * dt, dt=dt, force_limit=force_limit,
                                attractor=attractor)

    return jax.device_get(run(jnp.asarray(force, jnp.float32)))


def test_bystander_collisions_count_every_bystander_episode_and_none_of_pedestrian_0():
    cfg = MetricConfig()
    force = hand_built_force_record()
    np.testing.assert_array_equal(reference_episodes(force, cfg, HAND_DT), [3, 2, 1])
    m = online_metrics_of(force, cfg)
    assert float(m.bystander_collisions) == 3.0  # 2 + 1; pedestrian 0's re-contacts not counted
    assert float(m.secondary_collisions) == 5.0  # 3 + 2 + 1 episodes, beyond the first
    # Pedestrian 0 alone, however often re-touched: no bystander collision.
    m = online_metrics_of(np.where(np.arange(3) == 0, force, 0.0), cfg)
    assert (float(m.bystander_collisions), float(m.secondary_collisions)) == (0.0, 2.0)
    # A single bystander touch and nothing else: its first episode counts.
    only = np.zeros_like(force)
    only[250:260, 2] = 20.0
    m = online_metrics_of(only, cfg)
    assert (float(m.bystander_collisions), float(m.secondary_collisions)) == (1.0, 0.0)
    assert METRIC_UNITS["bystander_collisions"] == "-"
    assert "bystander_collisions" in PIECEWISE_CONSTANT_METRICS
    assert "bystander_collisions" not in INDICATOR_METRICS


def test_sliding_phase_exceedance_by_hand():
    """Worked by hand at 5 ms per sample, 400 samples, limit 130 N, hold 0.2 s (40 samples),
    transient_allowance 0.5 s (100 samples)."""
    cfg = MetricConfig()
    # Settled: a 300 N impact (samples 10-19) before the force settles at F_n = 45 N (window
    # from sample 20), then a 150 N excursion (200-209). Only the excursion is in the
    # sliding phase: 10 samples, 0.05 s, ∫ (150 - 130) dt = 1.0 N·s.
    f = np.zeros((400, 1))
    f[10:20], f[20:], f[200:210] = 300.0, 45.0, 150.0
    m = online_metrics_of(f, cfg)
    assert bool(m.settled)
    np.testing.assert_allclose(float(m.time_above_quasi_static), 0.1, atol=1e-6)
    np.testing.assert_allclose(float(m.sliding_time_above_quasi_static), 0.05, atol=1e-6)
    np.testing.assert_allclose(float(m.sliding_impulse_above_quasi_static), 1.0, rtol=1e-5)
    # Never settled: 150 N from sample 10 on (out of F_n ± 20 N). The phase starts 100
    # samples after the onset: samples 110-399, 1.45 s, 290 · 20 N · 5 ms = 29 N·s.
    f = np.zeros((400, 1))
    f[10:] = 150.0
    m = online_metrics_of(f, cfg)
    assert not bool(m.settled)
    np.testing.assert_allclose(float(m.sliding_time_above_quasi_static), 1.45, atol=1e-6)
    np.testing.assert_allclose(float(m.sliding_impulse_above_quasi_static), 29.0, rtol=1e-5)
    # Settled above the limit: F_n = 120 N, 135 N from sample 10 is in band at once, so the
    # settle window's own samples join the phase: 390 samples, 1.95 s, 390 · 5 N · 5 ms.
    f = np.zeros((400, 1))
    f[10:] = 135.0
    m = online_metrics_of(f, cfg, force_limit=120.0)
    assert bool(m.settled)
    np.testing.assert_allclose(float(m.sliding_time_above_quasi_static), 1.95, atol=1e-6)
    np.testing.assert_allclose(float(m.sliding_impulse_above_quasi_static), 9.75, rtol=1e-5)


def test_bystander_collisions_through_simulate_with_a_bystander_in_the_path():
    """A bystander standing 3.2 m ahead on the robot's path is hit (scenario 0); another
    scenario's bystander, where it was drawn, is not touched (scenario 1). Both against the
    episodes of the recorded forces."""
    cfg = SimConfig(horizon=HORIZON, record=True)
    sc = generate_scenarios(ScenarioConfig(count=2, seed=5, bystanders=1))
    sc = sc.replace(ped_position=sc.ped_position.at[0, 1].set([3.2, 0.0]))
    res = jax.device_get(simulate(SimParams(), sc, cfg))
    got = np.asarray(res.metrics.bystander_collisions)
    ref = [reference_episodes(np.asarray(res.trajectory.ped_force[i]), cfg.metrics)[1:].sum()
           for i in range(2)]
    np.testing.assert_array_equal(got, ref)
    assert got[0] >= 1 and np.asarray(res.metrics.bystander_impulse)[0] > 0
    assert got[1] == 0 and np.asarray(res.metrics.bystander_impulse)[1] == 0


#: The smooth statistics at temperature CONVERGED_TEMPERATURE against their exact
#: counterparts: absolute [N, s, N·s] (a time decided one sample differently, 5 ms, fails).
#: At τ the band's edge is smooth over a few τ N (and shifted out by τ log H N): at τ = 1e-3
#: one sample of the simulated batch, 1.3 mN out of band, still counted as in band.
CONVERGED_TEMPERATURE = 1e-4
CONVERGED_ATOL = 2e-3
CONVERGED_RTOL = 1e-4


def _smooth_vs_exact(m) -> dict:
    """max |smooth_<name> - <name>| over the batch, per exact name."""
    return {exact: float(np.max(np.abs(np.asarray(getattr(m, smooth), float)
                                       - np.asarray(getattr(m, exact), float))))
            for exact, smooth in SMOOTH_COUNTERPARTS.items()}


def ramped_force_records():
    """(3, 600, 1) force records [N] whose crossings of every threshold are ramps (none sits
    on a threshold): a 300 N impact decaying into F_n ± 20 N and settling, then a ramp to
    150 N and back (sliding exceedance), then a slow decay out of contact; a force hovering
    at the band's upper edge, 63-67 N, that settles late; and a force held at 150 N that
    never settles."""
    t = np.arange(600) * HAND_DT
    settled = np.where(t < 0.05, 0.0, 45.0 + 255.0 * np.exp(-(t - 0.05) / 0.04))
    settled += np.where((t > 1.5) & (t < 1.8), 105.0 * np.sin(np.pi * (t - 1.5) / 0.3), 0.0)
    settled = np.where(t > 2.5, 45.0 * np.exp(-(t - 2.5) / 0.05), settled)
    hovering = np.where(t < 0.05, 0.0, 65.0 + 2.0 * np.sin(2 * np.pi * t / 0.37) - 0.4 * t)
    unsettled = np.where(t < 0.05, 0.0, np.minimum(3000.0 * (t - 0.05), 150.0) + 0.3)
    return np.stack([settled, hovering, unsettled])[..., None]


def test_smooth_statistics_converge_to_the_exact_ones_on_hand_built_records():
    """As the temperature goes to 0 every smooth statistic tends to its exact counterpart on
    each record, and at temperature 1 they differ (the comparison is not trivial)."""
    cfg = MetricConfig()
    errors = {tau: [_smooth_vs_exact(online_metrics_of(f, cfg.at_temperature(tau)))
                    for f in ramped_force_records()]
              for tau in (1.0, 0.1, CONVERGED_TEMPERATURE)}
    for r, record in enumerate(ramped_force_records()):
        exact = online_metrics_of(record, cfg)
        for name in SMOOTH_COUNTERPARTS:
            value = abs(float(getattr(exact, name)))
            assert errors[CONVERGED_TEMPERATURE][r][name] <= (
                CONVERGED_ATOL + CONVERGED_RTOL * value), (r, name, errors)
    # Each record exercises its case, and temperature 1 is visibly away from the limit.
    exact = [online_metrics_of(f, cfg) for f in ramped_force_records()]
    assert bool(exact[0].settled) and bool(exact[1].settled) and not bool(exact[2].settled)
    assert float(exact[0].sliding_impulse_above_quasi_static) > 0.5
    assert float(exact[1].transient_time) > 0.3
    assert max(e["mean_force"] for e in errors[1.0]) > 10 * CONVERGED_ATOL
    assert max(e["transient_time"] for e in errors[1.0]) > 10 * CONVERGED_ATOL


def test_smooth_statistics_converge_on_a_simulated_batch_in_exact_mode():
    """Exact controller mode (the metric temperature does not change the trajectory): at
    temperature CONVERGED_TEMPERATURE each smooth statistic equals its exact counterpart over
    a batch that settles, does not settle and slides off the sensed arc."""
    sc = generate_scenarios(ScenarioConfig(count=12, seed=11))
    runs = {tau: jax.device_get(simulate(SimParams(), sc, SimConfig(
        horizon=3.0, metrics=MetricConfig().at_temperature(tau))).metrics)
        for tau in (1.0, CONVERGED_TEMPERATURE)}
    m = runs[CONVERGED_TEMPERATURE]
    for exact, smooth in SMOOTH_COUNTERPARTS.items():
        np.testing.assert_allclose(np.asarray(getattr(m, smooth)), np.asarray(getattr(m, exact)),
                                   rtol=CONVERGED_RTOL, atol=CONVERGED_ATOL, err_msg=smooth)
    settled = np.asarray(m.settled)
    assert settled.any() and (np.asarray(m.contacted) & ~settled).any()
    assert _smooth_vs_exact(runs[1.0])["mean_force"] > 10 * CONVERGED_ATOL


def test_metric_temperature_scales_every_width_and_rejects_zero():
    cfg = MetricConfig().at_temperature(0.5)
    for name in ("force_width", "speed_width", "smooth_force_width", "smooth_contact_width",
                 "smooth_hold_width", "smooth_arc_width"):
        assert getattr(cfg, name) == 0.5 * getattr(MetricConfig(), name), name
    assert cfg.band == MetricConfig().band
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="temperature"):
            MetricConfig().at_temperature(bad)
