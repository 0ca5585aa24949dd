"""Gain sensitivities: forward mode against reverse mode and finite differences, elasticities,
aggregation by condition, and the ``jaxslide sensitivity`` command."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import head_on_scenarios
from jaxslide import grouping
from jaxslide.cli import build_parser, main
from jaxslide.control.sliding_ds import ControllerParams
from jaxslide.metrics import INDICATOR_METRICS, PIECEWISE_CONSTANT_METRICS
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
from jaxslide.simulate import SimConfig, SimParams, simulate
from jaxslide.tune import sensitivity as sens

REVERSE_RTOL = 1e-7  # forward against reverse mode, float64 (same derivative, other order)
FD_RTOL = 1e-4  # forward mode against central differences, float64, smooth metric
GAINS = ("virtual_mass", "normal_damping", "force_limit", "max_contact_speed")
HORIZON = 1.2  # [s]: approach 0.3 s, impact, transient and the start of the slide
#: remat: the same model (bit for bit), with a rolled sub-step loop that compiles the reverse
#: pass in half the time; both float64 tests share it, so the second reuses the Jacobian.
CONFIG = SimConfig(horizon=HORIZON, remat=True)


def _static_head_on():
    """Two braced adults hit at γ ≈ π/6 (Experiment A), in the current default float."""
    return head_on_scenarios([0.5, 1.0], approach_time=0.3)


def _smooth():
    return SimParams(controller=ControllerParams(mode="smooth", temperature=1.0))


@pytest.mark.slow
def test_forward_mode_jacobian_equals_reverse_mode():
    cfg = CONFIG
    with jax.enable_x64(True):
        sc, params = _static_head_on(), sens.as_float64(_smooth())
        fwd = sens.sensitivities(params, sc, cfg, GAINS)
        x0 = jnp.asarray([float(getattr(params.controller.sliding, g)) for g in GAINS])

        names = ("mean_force", "peak_force", "progress", "impulse_above_quasi_static")

        def metrics(values):  # (N, 4), differentiated in reverse mode, one VJP per output
            m = simulate(sens.with_gains(params, GAINS, values), sc, cfg).metrics
            return jnp.stack([getattr(m, n) for n in names], -1)

        rev = np.asarray(jax.jit(jax.jacrev(metrics))(x0))  # (N, 4, G)
    for k, name in enumerate(names):
        ad = np.asarray(fwd.jacobian)[:, fwd.metric_names.index(name)]
        scale = max(np.abs(rev[:, k]).max(), 1e-12)
        np.testing.assert_allclose(ad, rev[:, k], rtol=REVERSE_RTOL, atol=REVERSE_RTOL * scale,
                                   err_msg=name)
    # Informative: the force limit moves the sliding force of both runs.
    k = fwd.metric_names.index("mean_force")
    assert np.all(np.asarray(fwd.jacobian[:, k, GAINS.index("force_limit")]) > 0.05)


def test_forward_mode_matches_central_differences_in_smooth_mode():
    cfg = CONFIG
    with jax.enable_x64(True):
        sc, params = _static_head_on(), sens.as_float64(_smooth())
        ad = np.asarray(sens.sensitivities(params, sc, cfg, GAINS).jacobian)
        fd = sens.finite_differences(params, sc, cfg, GAINS)
        report = sens.check_against_finite_differences(params, sc, cfg, GAINS, samples=2,
                                                       modes=("smooth",))
    k, j = sens.SENSITIVITY_METRICS.index("mean_force"), GAINS.index("force_limit")
    assert np.all(np.abs(ad[:, k, j]) > 0.05), ad[:, k, j]  # not a trivially zero pair
    np.testing.assert_allclose(ad[:, k, j], fd[:, k, j], rtol=FD_RTOL)
    # The same agreement, as the report states it.
    entry = report["modes"]["smooth"]["agreement"]["mean_force"]["force_limit"]
    assert entry["fraction_within_tolerance"] == 1.0 and not entry["zero"]
    assert entry["max_relative_error"] < FD_RTOL
    # Every smooth (not piecewise-constant) metric agrees on this case too.
    for name in ("peak_force", "mean_force", "std_force", "progress", "lateral_deviation"):
        for gain in GAINS:
            a = report["modes"]["smooth"]["agreement"][name][gain]
            assert a["max_relative_error"] < sens.FD_TOLERANCE, (name, gain, a)


def test_sensitivities_in_float32_have_the_documented_shapes():
    sc = head_on_scenarios([0.75], approach_time=0.2)
    s = sens.sensitivities(_smooth(), sc, SimConfig(horizon=0.5, substeps=1),
                           ("force_limit", "virtual_mass"))
    n, k, g = 1, len(sens.SENSITIVITY_METRICS), 2
    assert s.metrics.shape == (n, k) and s.jacobian.shape == (n, k, g)
    assert s.elasticity.shape == (n, k, g) and s.metrics.dtype == jnp.float32
    assert not set(INDICATOR_METRICS) & set(s.metric_names)
    assert np.all(np.isfinite(np.asarray(s.jacobian)))
    # Piecewise-constant metrics have a zero derivative by construction.
    for name in PIECEWISE_CONSTANT_METRICS:
        assert np.all(np.asarray(s.jacobian)[:, s.metric_names.index(name)] == 0.0), name


@pytest.mark.parametrize("gains, message", [
    (("virtual_mass", "stiffness"), "unknown gain"),
    (("mass",), "virtual_mass"),  # the message lists the real names
    (("force_limit", "force_limit"), "more than once"),
    ((), "at least one gain"),
])
def test_invalid_gain_names_raise_a_clear_error(gains, message):
    with pytest.raises(ValueError, match=message):
        sens.check_gains(gains)
    with pytest.raises(ValueError, match=message):
        sens.sensitivities(SimParams(), head_on_scenarios([0.5]), SimConfig(horizon=0.1), gains)


def test_elasticity_is_jacobian_times_gain_over_metric():
    metrics = np.array([[10.0, 0.0], [-4.0, 2.0]])  # (N=2, K=2); metric 1 of scenario 0 is 0
    jac = np.arange(8.0).reshape(2, 2, 2) + 1.0
    gains = np.array([2.0, 0.0])  # elasticity of a zero gain is undefined
    e = np.asarray(sens.elasticities(metrics, jac, gains))
    assert e[0, 0, 0] == pytest.approx(1.0 * 2.0 / 10.0)
    assert e[1, 0, 0] == pytest.approx(5.0 * 2.0 / -4.0)
    assert e[1, 1, 0] == pytest.approx(7.0 * 2.0 / 2.0)
    assert np.isnan(e[0, 1, 0]) and np.all(np.isnan(e[:, :, 1]))


def test_aggregation_bins_cover_every_scenario_once():
    sc = generate_scenarios(ScenarioConfig(count=40, seed=3))
    bins = grouping.condition_groupings(sc, angle_range=(-1.0, 1.0))
    assert set(bins) == set(grouping.CONDITIONS)
    assert len(bins["speed"].labels) == 4
    assert len(bins["impact_angle"].labels) == grouping.ANGLE_BINS
    rng = np.random.default_rng(0)
    values = rng.normal(size=(sc.size, 3, 2))
    values[0, 0, 0] = np.nan  # an undefined elasticity is left out, not propagated
    agg = sens.aggregate_by_condition(values, bins, ("a", "b", "c"), ("g", "h"))
    for name, by in bins.items():
        assert sum(agg[name]["count"]) == sc.size, name
        assert np.bincount(by.index, minlength=by.size).tolist() == agg[name]["count"]
    # Bin statistics equal a direct computation.
    speed = np.asarray(sc.nominal_speed)
    sel = np.isclose(speed, 0.75)
    b = bins["speed"].labels.index("0.75 m/s")
    assert agg["speed"]["mean"]["b"]["h"][b] == pytest.approx(values[sel, 1, 1].mean())
    assert agg["speed"]["std"]["c"]["g"][b] == pytest.approx(values[sel, 2, 0].std())
    b0 = bins["speed"].index[0]
    sel0 = bins["speed"].index == b0
    assert agg["speed"]["mean"]["a"]["g"][b0] == pytest.approx(np.nanmean(values[sel0, 0, 0]))
    count, mean = sens.speed_angle_grid(values, bins)
    assert count.sum() == sc.size and mean.shape == count.shape + (3, 2)
    i, j = bins["speed"].index[1], bins["impact_angle"].index[1]
    cell = (bins["speed"].index == i) & (bins["impact_angle"].index == j)
    np.testing.assert_allclose(mean[i, j], values[cell].mean(0))


def test_group_rows_by_hand():
    """Rows of non-empty bins in bin order, crossed labels, means in the column's dtype."""
    a = grouping.by_category("behaviour", [1, 0, 1, 1], ("static", "walking", "adversarial"))
    b = grouping.by_category("pedestrian", [0, 0, 1, 0], ("adult", "child"))
    rows = grouping.group_rows(grouping.cross(a, b), {"x": np.array([1.0, 2.0, 3.0, 5.0])})
    assert rows == [{"behaviour": "static", "pedestrian": "adult", "count": 1, "x": 2.0},
                    {"behaviour": "walking", "pedestrian": "adult", "count": 2, "x": 3.0},
                    {"behaviour": "walking", "pedestrian": "child", "count": 1, "x": 3.0}]
    levels = grouping.by_levels("speed", [0.5, 1.0, 0.5000001, 2.0], (0.5, 1.0))
    rows = grouping.group_rows(levels, {"x": np.array([1.0, 2.0, 3.0, 4.0])}, std=True,
                               count_key="repetitions")
    assert rows == [{"speed": 0.5, "repetitions": 2, "x": 2.0, "x_std": 1.0},
                    {"speed": 1.0, "repetitions": 1, "x": 2.0, "x_std": 0.0}]


def test_relative_differences_use_the_sample_scale():
    ad = np.array([[[1.0]], [[1e-6]], [[0.0]]])
    fd = np.array([[[1.001]], [[2e-6]], [[0.0]]])
    rel = sens.relative_differences(ad, fd)[:, 0, 0]
    assert rel[0] == pytest.approx(1e-3 / 1.001)
    assert rel[1] == pytest.approx(1e-6 / (sens.FD_SCALE_FLOOR * 1.001))
    assert rel[2] == 0.0
    a = sens.agreement(ad, fd, ("m",), ("g",), tolerance=1e-2)["m"]["g"]
    assert a["fraction_within_tolerance"] == pytest.approx(1.0)
    a = sens.agreement(ad, -fd, ("m",), ("g",))["m"]["g"]
    # Scenario 0 disagrees; scenario 1's 3e-6 is small on the sample's scale; 2 is zero.
    assert a["fraction_within_tolerance"] == pytest.approx(2.0 / 3.0)
    assert a["correlation"] == pytest.approx(-1.0)


@pytest.mark.slow
def test_cli_writes_json_and_plots(tmp_path, capsys):
    cfg = tmp_path / "run.toml"
    cfg.write_text("[scenarios]\ncount = 64\nseed = 1\n[simulation]\nsubsteps = 1\n"
                   "[controller]\nmode = \"exact\"\n")
    out = tmp_path / "out"
    # fd-samples = count: the sample has the batch's shapes, so its jitted functions are reused.
    args = build_parser().parse_args(["sensitivity", "--config", str(cfg), "--out", str(out),
                                 "--count", "4", "--horizon", "1.0", "--fd-samples", "4",
                                 "--gains", "force_limit", "virtual_mass", "--per-scenario"])
    assert args.func(args) == 0
    report = json.loads((out / "sensitivity.json").read_text())
    k = len(sens.SENSITIVITY_METRICS)
    assert report["config"]["mode"] == "smooth"  # --mode's default replaces the config's
    assert report["config"]["count"] == 4 and report["config"]["horizon"] == 1.0
    assert report["gains"] == ["force_limit", "virtual_mass"]
    assert np.asarray(report["per_scenario"]["derivative"], float).shape == (4, k, 2)
    assert set(report["finite_differences"]["modes"]) == {"smooth", "exact"}
    for name in grouping.CONDITIONS:
        assert sum(report["aggregates"]["derivative"][name]["count"]) == 4
    assert "versions" in report and "jax" in report["versions"]
    for name in [f"heatmap_{m}.png" for m in sens.KEY_METRICS] + ["bars.png"]:
        assert (out / name).stat().st_size > 10_000, name
    printed = capsys.readouterr().out
    assert "FD smooth" in printed and "FD exact" in printed and "mean_force" in printed


def test_cli_rejects_a_bad_gain_before_simulating(tmp_path, capsys):
    assert main(["sensitivity", "--out", str(tmp_path), "--gains", "mass"]) == 2
    assert "unknown gain" in capsys.readouterr().err
    assert not (tmp_path / "sensitivity.json").exists()


def test_cli_rejects_a_relative_secant_of_a_zero_gain_before_simulating(tmp_path, capsys):
    """λ_t is 0 at the paper's gains: ±5 % of it is no step, so --secant-scale gain is refused
    at the boundary, naming the flag and the gain (the range scale takes it)."""
    assert main(["sensitivity", "--out", str(tmp_path), "--gains", "tangential_damping",
                 "--secant-scale", "gain"]) == 2
    err = capsys.readouterr().err
    assert "--secant-scale" in err and "tangential_damping = 0" in err
    assert not (tmp_path / "sensitivity.json").exists()
