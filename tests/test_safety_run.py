"""jaxslide safety: the importance-sampling proposal on known answers, the chunk stream, the
streamed run against the same chunks simulated directly, resume, and the command line."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from jaxslide.cli import main
from jaxslide.config.run import RunConfig
from jaxslide.model.scenarios import (BEHAVIOURS, ScenarioConfig, collision_draws,
                                      generate_scenarios)
from jaxslide.safety import run as safety
from jaxslide.safety.sampling import (Proposal, chunk_seed, density_ratio, draw_chunk,
                                      importance_conditions)
from jaxslide.safety.stats import SafetyChunk, SafetyCounts, SafetySpec
from jaxslide.simulate import SimConfig, SimParams, simulate
from jaxslide.validate import ConfigError

pytestmark = pytest.mark.xdist_group("safety_run")

#: Draws of the known-answer checks (NumPy only, no simulation).
DRAWS = 200_000
#: A Monte Carlo estimate must lie within this many standard errors of the exact value.
Z_TOLERANCE = 4.0
#: Simulated time of the streamed runs [s] (long enough for every contact to start).
HORIZON = 1.5


def corner_draws(config, proposal, seed=1):
    d = collision_draws(dataclasses.replace(config, count=DRAWS))
    rng = np.random.default_rng(seed)
    return d, importance_conditions(rng, config, proposal, d["speed"], d["angle"],
                                    d["behaviour"])


@pytest.mark.parametrize("config, corner, exact", [
    # fastest listed speed (1/4) × |γ₀| < 0.1 (0.2 / 2) × adversarial (0.2)
    (ScenarioConfig(), lambda v, a, b: (v == 1.25) & (np.abs(a) < 0.1), 0.25 * 0.1 * 0.2),
    # speed > 1.2 on a range (0.1 / 0.8) × γ₀ in [-0.05, 0.05] of [-0.5, 0.5] (0.1) × adv.
    (ScenarioConfig(speed_range=(0.5, 1.3), impact_angle_range=(-0.5, 0.5)),
     lambda v, a, b: (v > 1.2) & (np.abs(a) < 0.05), 0.125 * 0.1 * 0.2),
    # a speed range of zero width is one speed (no tilt) × |γ₀| < 0.1 (0.1) × adversarial
    (ScenarioConfig(speed_range=(1.0, 1.0)), lambda v, a, b: np.abs(a) < 0.1, 0.1 * 0.2),
])
def test_importance_weights_unbiased_on_a_known_corner(config, corner, exact):
    """P(fast, central, adversarial) from the proposal's weighted draws equals its exact
    value under p; E_q[w] = 1; the proposal puts several times more draws in the corner."""
    proposal = Proposal()
    d, (v, a, b, w) = corner_draws(config, proposal)
    x = corner(v, a, b) & (b == BEHAVIOURS.index("adversarial"))
    estimate = np.sum(w * x) / np.sum(w)
    se = np.sqrt(np.sum(w * w * (x - estimate) ** 2)) / np.sum(w)
    assert abs(estimate - exact) < Z_TOLERANCE * se
    assert abs(w.mean() - 1.0) < Z_TOLERANCE * w.std() / np.sqrt(DRAWS)
    assert w.max() <= 1.0 / proposal.defensive + 1e-12
    plain = corner(d["speed"], d["angle"], d["behaviour"]) & (
        d["behaviour"] == BEHAVIOURS.index("adversarial"))
    assert x.mean() > 5 * plain.mean()
    # the ratio q'/p is a normalised density ratio: its mean under p is 1
    r = density_ratio(config, proposal, d["speed"], d["angle"], d["behaviour"])
    assert abs(r.mean() - 1.0) < Z_TOLERANCE * r.std() / np.sqrt(DRAWS)


def test_proposal_settings_are_checked():
    with pytest.raises(ConfigError, match=r"proposal.defensive = 0.0 is outside the allowed "
                                          r"range \(0, 1\]"):
        Proposal(defensive=0.0)
    with pytest.raises(ConfigError, match=r"proposal.speed_tilt = -1 is outside"):
        Proposal(speed_tilt=-1)
    with pytest.raises(ConfigError, match="importance sampling"):
        draw_chunk(ScenarioConfig(family="crowd"), 0, 4, Proposal())


def test_chunks_are_one_stream():
    """Plain chunk c is the generator's draw from chunk_seed(seed, c); chunks are distinct
    and do not depend on how many follow."""
    config = ScenarioConfig(seed=7)
    a, wa = draw_chunk(config, 2, 5)
    b = generate_scenarios(dataclasses.replace(config, count=5, seed=chunk_seed(7, 2)))
    assert wa is None
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    c, _ = draw_chunk(config, 3, 5)
    assert not np.array_equal(np.asarray(a.impact_angle), np.asarray(c.impact_angle))
    _, w1 = draw_chunk(config, 2, 5, Proposal())
    _, w2 = draw_chunk(config, 2, 5, Proposal())
    np.testing.assert_array_equal(w1, w2)


def small_run(**scenarios):
    return RunConfig(params=SimParams(), sim=SimConfig(horizon=HORIZON),
                     scenarios=ScenarioConfig(**scenarios))


def test_streamed_run_counts_the_chunks_it_simulated(tmp_path):
    """Count 10 in chunks of 4 (the last one cut to 2), gain sets paper and none: the
    accumulators equal those of the same chunks simulated here and folded in one go, and
    the paired table agrees with both sets' counts."""
    run = small_run(seed=3)
    base = SimParams()
    sets = safety.gain_sets(["paper", "none"], base)
    settings = safety.SafetySettings(count=10, chunk=4, horizon=HORIZON)
    doc = safety.run_safety(run, sets, settings, tmp_path, progress=False)
    sim = SimConfig(horizon=HORIZON)
    for k, s in enumerate(sets):
        metrics, groups, spec = [], [], None
        for c in range(3):
            sc, _ = draw_chunk(run.scenarios, c, 4)
            g = safety.safety_grouping(sc, run.scenarios)
            spec = spec or SafetySpec.from_grouping(g)
            metrics.append(jax.device_get(simulate(s.params, sc, sim).metrics))
            groups.append(g.index)
        cat = jax.tree_util.tree_map(lambda *x: np.concatenate(x)[:10], *metrics)
        direct = SafetyCounts.empty(spec).update(
            SafetyChunk.from_metrics(cat, np.concatenate(groups)[:10])).result()
        got = doc["results"][s.label]
        assert got["overall"]["n"] == 10
        assert got["overall"]["events"] == direct["overall"]["events"]
        assert got["overall"]["exposure"] == direct["overall"]["exposure"]
        assert got["overall"]["peak_force"]["max"] == float(cat.peak_force.max())
        worst = got["worst"]
        assert worst[0]["peak_force"] == float(cat.peak_force.max())
        assert [w["peak_force"] for w in worst] == sorted(cat.peak_force.astype(float),
                                                          reverse=True)
    diff = doc["differences"][0]
    assert (diff["a"], diff["b"]) == ("paper", "none")
    for e, entry in diff["overall"]["events"].items():
        assert entry["a"] == doc["results"]["paper"]["overall"]["events"][e]["fraction"]
        assert entry["b"] == doc["results"]["none"]["overall"]["events"][e]["fraction"]
    saved = json.loads((tmp_path / "safety.json").read_text())
    assert saved["rollouts"] == 20 and saved["config"]["sampling"] == "plain"
    assert (tmp_path / "report.pdf").stat().st_size > 10_000


def test_resume_extends_a_run_to_the_same_counts(tmp_path):
    """6 scenarios in chunks of 4 (the second chunk half counted), then --resume to 12,
    equals 12 at once; a smaller count and another gain set are refused."""
    run = small_run(seed=4)
    sets = safety.gain_sets(["paper"], SimParams())
    whole = safety.run_safety(run, sets, safety.SafetySettings(count=12, chunk=4,
                                                               horizon=HORIZON),
                              tmp_path / "whole", progress=False)
    safety.run_safety(run, sets, safety.SafetySettings(count=6, chunk=4, horizon=HORIZON),
                      tmp_path / "part", progress=False)
    with pytest.raises(ConfigError, match="--count = 5 is below the 6 scenarios"):
        safety.run_safety(run, sets, safety.SafetySettings(count=5, chunk=4,
                                                           horizon=HORIZON),
                          tmp_path / "part", resume=True, progress=False)
    resumed = safety.run_safety(run, sets, safety.SafetySettings(count=12, chunk=4,
                                                                 horizon=HORIZON),
                                tmp_path / "part", resume=True, progress=False)
    a, b = whole["results"]["paper"], resumed["results"]["paper"]
    assert a["overall"]["n"] == b["overall"]["n"] == 12
    assert a["overall"]["events"] == b["overall"]["events"]
    assert a["worst"] == b["worst"]
    np.testing.assert_allclose(a["overall"]["exposure"]["impulse_above_transient"]["sum"],
                               b["overall"]["exposure"]["impulse_above_transient"]["sum"],
                               rtol=1e-12)
    # the checkpoint's accumulators come back in their own dtypes, not JAX's 32-bit defaults
    spec = SafetySpec.from_grouping(safety.safety_grouping(draw_chunk(run.scenarios, 0, 1)[0],
                                                           run.scenarios))
    state = safety.SafetyState.load(tmp_path / "part" / safety.CHECKPOINT, spec, 1, False,
                                    safety._fingerprint(run, sets, safety.SafetySettings(
                                        count=12, chunk=4, horizon=HORIZON), {}))
    assert state.done == 12
    assert state.counts[0].n.dtype == np.int64 and state.counts[0].sums.dtype == np.float64
    other = safety.gain_sets(["none"], SimParams())
    with pytest.raises(ConfigError, match="another run"):
        safety.run_safety(run, other, safety.SafetySettings(count=12, chunk=4,
                                                            horizon=HORIZON),
                          tmp_path / "part", resume=True, progress=False)


def test_gain_sets(tmp_path):
    gains = tmp_path / "tuned" / "gains.json"
    gains.parent.mkdir()
    gains.write_text(json.dumps({"force_limit": 30.0, "virtual_mass": 4.0}))
    sets = safety.gain_sets(["paper", "freeze", str(gains.parent), f"b={gains}"], SimParams())
    assert [s.label for s in sets] == ["paper", "freeze", "tuned", "b"]
    assert [s.params.controller.kind for s in sets] == ["sliding_ds", "freeze", "sliding_ds",
                                                        "sliding_ds"]
    assert float(sets[2].params.controller.sliding.force_limit) == 30.0
    assert all(s.params.controller.mode == "exact" for s in sets)
    with pytest.raises(ConfigError, match=r"label\(s\) \['paper'\] given twice"):
        safety.gain_sets(["paper", "paper"], SimParams())
    with pytest.raises(FileNotFoundError, match="no such file"):
        safety.gain_sets(["nosuch.json"], SimParams())
    with pytest.raises(ConfigError, match="label 'a b' has characters"):
        safety.gain_sets(["a b=paper"], SimParams())


@pytest.mark.parametrize("flags, message", [
    (["--count", "0"], "--count = 0 is outside the allowed range"),
    (["--chunk", "0", "--count", "4"], "--chunk = 0 is outside the allowed range"),
    (["--defensive", "0.5"], "--defensive: proposal settings need --importance"),
    (["--importance", "--defensive", "2"], "proposal.defensive = 2.0 is outside"),
    (["--confidence", "1.5"], "--confidence = 1.5 is outside"),
    (["--gains", "x=nosuch"], "no such file nosuch"),
])
def test_cli_refuses_bad_flags(tmp_path, capsys, flags, message):
    assert main(["safety", "--out", str(tmp_path / "o"), "--no-progress"] + flags) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o" / "checkpoint.npz").exists()


def test_cli_importance_run(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[simulation]\nhorizon = 1.5\n")
    assert main(["safety", "--config", str(cfg), "--out", str(tmp_path / "o"), "--count", "6",
                 "--chunk", "3", "--importance", "--no-progress"]) == 0
    doc = json.loads((tmp_path / "o" / "safety.json").read_text())
    overall = doc["results"]["paper"]["overall"]
    assert doc["config"]["sampling"] == "importance" and "weighted" in overall
    assert 0 < overall["weighted"]["ess"] <= 6
    assert doc["differences"] == []
    assert "wrote" in capsys.readouterr().out


def test_report_reads_the_weighted_estimate_where_there_is_one():
    plain = {"n": 10, "events": {"sliding": {"fraction": 0.1, "lo": 0.01, "hi": 0.4}}}
    weighted = {**plain, "weighted": {"events": {"sliding": {"estimate": 0.05, "lo": 0.02,
                                                             "hi": 0.09}}}}
    from jaxslide.safety.report import estimate
    assert estimate(plain, "sliding") == (0.1, 0.01, 0.4)
    assert estimate(weighted, "sliding") == (0.05, 0.02, 0.09)
    assert all(np.isnan(x) for x in estimate({"n": 0}, "sliding"))
