"""Online metrics (accumulated inside the scan) against a plain NumPy computation from the
recorded trajectory, with the definitions of jaxslide/metrics.py written out again."""

import numpy as np
import jax

from jaxslide.metrics import METRIC_NAMES, RMS_FLOOR, SLIDING_TIME_FLOOR, MetricConfig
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
    episodes = 0
    for p in range(force.shape[1]):
        gap = 1e3
        for k in range(T):
            touching = force[k, p] > cfg.event_force
            if touching and gap > cfg.reconnect_gap:
                episodes += 1
            gap = 0.0 if touching else gap + dt
    out["secondary_collisions"] = max(episodes - 1, 0)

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
    return out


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
    "in contact, below the transient limit": lambda r: (r["contacted"]
                                                         and r["time_above_transient"] == 0),
    "force above F_n": lambda r: r["force_error"] > 0,
    "force below F_n": lambda r: r["force_error"] < 0,
    "secondary collision": lambda r: r["secondary_collisions"] > 0,
    "bystander hit": lambda r: r["bystander_impulse"] > 0,
    "hull contact": lambda r: r["hull_contact_time"] > 0,
    "reached the goal": lambda r: r["reached_goal"],
    "did not reach the goal": lambda r: not r["reached_goal"],
    "frozen": lambda r: r["frozen_time"] > 0,
}


def test_online_metrics_match_the_offline_reference():
    """Every metric against the offline reference, on the paper's four speeds and on generated
    scenarios with bystanders (one of them moved onto the robot's path, 3.2 m ahead, so that
    it is hit), which between them cover each case of COVERAGE."""
    cfg = SimConfig(horizon=HORIZON, record=True)
    generated = generate_scenarios(ScenarioConfig(count=12, seed=5, bystanders=2))
    generated = generated.replace(ped_position=generated.ped_position.at[3, 1].set([3.2, 0.0]))
    scenarios = [paper_speed_scenarios(repetitions=1, seed=2), generated]
    refs = []
    for sc in scenarios:
        res = jax.device_get(simulate(SimParams(), sc, cfg))
        for i in range(sc.size):
            ref = reference_metrics(res.trajectory, i, np.asarray(sc.attractor[i]), cfg.metrics)
            for key, value in ref.items():
                got = float(np.asarray(getattr(res.metrics, key))[i])
                if key == "std_force":
                    np.testing.assert_allclose(got**2, value**2, rtol=2 * METRIC_RTOL,
                                               atol=STD_VARIANCE_ATOL,
                                               err_msg=f"scenario {i}: std_force²")
                    continue
                np.testing.assert_allclose(got, value, rtol=METRIC_RTOL, atol=METRIC_ATOL,
                                           err_msg=f"scenario {i}: {key}")
            refs.append(ref)
    assert set(refs[0]) == set(METRIC_NAMES), "the reference must define every metric"
    missing = [case for case, holds in COVERAGE.items() if not any(holds(r) for r in refs)]
    assert not missing, f"no reference scenario exercises: {missing}"
