"""The derivative against secants over growing steps (the secant ladder and its check), and,
on a small batch, the study's statement: for the smooth statistics, derivative and ±5 %
secant agree in sign and within SECANT_TOLERANCE wherever the study does not flag them."""

import jax
import numpy as np
import pytest

from jaxslide.control.sliding_ds import ControllerParams
from jaxslide.metrics import SMOOTH_COUNTERPARTS
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
from jaxslide.simulate import SimConfig, SimParams, simulate
from jaxslide.tune import sensitivity as sens
from jaxslide.tune.gains import param_range


def test_ladder_steps_run_from_the_fd_scale_to_the_secant():
    values = np.array([45.0, 0.5])
    names = ("force_limit", "max_contact_speed")
    steps = sens.ladder_steps(values, names, count=4)
    widths = sens.range_widths(names, "linear_ds")
    np.testing.assert_allclose(steps[0], [sens.FD_RELATIVE_STEP * 45.0, sens.FD_RELATIVE_STEP])
    np.testing.assert_allclose(steps[-1], sens.SECANT_FRACTION * widths)
    ratios = steps[1:] / steps[:-1]
    np.testing.assert_allclose(ratios, np.broadcast_to(ratios[0], ratios.shape))  # geometric
    for j, name in enumerate(names):
        lo, hi = param_range(name)
        assert widths[j] == hi - lo
    with pytest.raises(ValueError, match="at least 2"):
        sens.ladder_steps(values, names, count=1)


#: The gain-scale secant against the same central difference worked here (the same float
#: products of the same rollouts: only the summation order of the batch may differ).
SECANT_RTOL = 1e-6


def test_gain_scale_ladder_ends_at_a_fraction_of_the_gain():
    values = np.array([2.0, 45.0])
    names = ("virtual_mass", "force_limit")
    np.testing.assert_allclose(sens.secant_units(values, names, scale="gain"), values)
    np.testing.assert_allclose(sens.secant_units(values, names),
                               sens.range_widths(names, "linear_ds"))
    steps = sens.ladder_steps(values, names, count=3, scale="gain")
    np.testing.assert_allclose(steps[-1], sens.SECANT_FRACTION * values)
    np.testing.assert_allclose(steps[0], sens.FD_RELATIVE_STEP * values)
    # ±5 % of M's range is a quarter of M = 2 kg or more; ±5 % of the gain is 0.1 kg.
    assert sens.ladder_steps(values, names)[-1, 0] > 5 * steps[-1, 0]
    with pytest.raises(ValueError, match="tangential_damping = 0"):
        sens.secant_units(np.array([0.0]), ("tangential_damping",), scale="gain")
    with pytest.raises(ValueError, match="secant scale = 'value'"):
        sens.secant_units(values, names, scale="value")


def test_gain_scale_secant_is_the_central_difference_over_five_percent_of_the_gain():
    """Two scenarios, 1 s: secant_sensitivities with scale "gain" is (m(1.05 g) − m(0.95 g)) /
    (0.1 g) per scenario, metric and gain, worked here from metric_values; and it differs
    from the range-scale secant where the steps differ (M), so the option changes something."""
    config = SimConfig(horizon=1.0, substeps=1)
    sc = generate_scenarios(ScenarioConfig(count=2, seed=1))
    params = SimParams(controller=ControllerParams(mode="smooth", temperature=1.0))
    names = ("virtual_mass", "force_limit")
    values = sens.gain_vector(params, names)
    got = sens.secant_sensitivities(params, sc, config, names, scale="gain")
    for j in range(len(names)):
        h = sens.SECANT_FRACTION * float(values[j])
        up = sens.metric_values(params, sc, values.at[j].set(values[j] + h), config, names)
        down = sens.metric_values(params, sc, values.at[j].set(values[j] - h), config, names)
        want = (np.asarray(up, float) - np.asarray(down, float)) / (2.0 * h)
        np.testing.assert_allclose(got[..., j], want, rtol=SECANT_RTOL,
                                   atol=SECANT_RTOL * np.abs(want).max())
    by_range = sens.secant_sensitivities(params, sc, config, names)
    k = list(sens.SENSITIVITY_METRICS).index("peak_force")
    assert np.abs(got[:, k, 0] - by_range[:, k, 0]).max() > 0.01 * np.abs(got[:, k, 0]).max()


def test_step_agreement_by_hand():
    """Four pairs (K = 4 metrics, G = 1 gain), N = 2 scenarios, three rungs: one agrees at
    every step; one departs at the third rung (40 % off); one differs in sign at the FD scale;
    one is identically zero."""
    jac = np.array([[[1.0], [2.0], [1.0], [0.0]],
                    [[1.0], [2.0], [1.0], [0.0]]])  # (N, K, G)
    ladder = np.stack([np.array([[[1.0], [2.0], [-1.0], [0.0]]] * 2),
                       np.array([[[1.1], [2.2], [-1.0], [0.0]]] * 2),
                       np.array([[[0.9], [2.8], [1.0], [0.0]]] * 2)])  # (L, N, K, G)
    steps = np.array([[0.01], [0.1], [1.0]])
    metrics = np.full((2, 4), 10.0)
    out = sens.step_agreement(jac, ladder, steps, metrics, ("a", "b", "c", "z"), ("g",),
                              ranges=np.array([20.0]))
    a, b, c, z = (out[m]["g"] for m in "abcz")
    assert a["agrees_up_to"] == pytest.approx(1.0 / 20.0) and not a["rough"]
    assert a["agree"] == [True, True, True]
    # |2 - 2.8| = 0.8 > 0.25 * 2.8: departs at the third rung.
    assert b["agree"] == [True, True, False] and b["rough"]
    assert b["agrees_up_to"] == pytest.approx(0.1 / 20.0)
    # Opposite sign at the FD scale: no step; agreeing again at the top does not count.
    assert c["agrees_up_to"] is None and c["rough"] and c["agree"][-1]
    assert not z["rough"] and z["agrees_up_to"] == pytest.approx(0.05)
    assert b["secants"] == pytest.approx([2.0, 2.2, 2.8]) and b["derivative"] == 2.0
    assert sens.rough_pairs({"secant_check": out}) == {"b": ["g"], "c": ["g"]}
    # A slope below the floor (SECANT_SCALE_FLOOR of the metric's scale per range) is zero.
    tiny = sens.step_agreement(jac * 1e-6, ladder * -1e-6, steps, metrics, ("a", "b", "c", "z"),
                               ("g",), ranges=np.array([20.0]))
    assert not any(v["g"]["rough"] for v in tiny.values())
    # With the gain's value (2) as the unit, the same steps are fractions of 2, not of 20.
    of_gain = sens.step_agreement(jac, ladder, steps, metrics, ("a", "b", "c", "z"), ("g",),
                                  ranges=np.array([20.0]), units=np.array([2.0]))
    assert of_gain["b"]["g"]["agrees_up_to"] == pytest.approx(0.1 / 2.0)
    assert of_gain["a"]["g"]["fractions"] == pytest.approx([0.005, 0.05, 0.5])
    assert of_gain["b"]["g"]["rough"] and not of_gain["a"]["g"]["rough"]


#: The small batch of the study test: the default scenarios' conditions, 2 s.
STUDY_COUNT = 6
STUDY_HORIZON = 2.0
STUDY_GAINS = ("force_limit", "max_contact_speed")


@pytest.mark.slow
def test_unflagged_smooth_statistics_agree_with_the_secant_in_sign_and_size():
    """The study of a small batch (smooth mode, float64): for every smooth statistic and gain
    the study does not flag, the mean derivative and a ±5 % secant computed here, by direct
    simulation, agree in sign and within SECANT_TOLERANCE; every flagged pair does disagree
    at some rung of its ladder; and enough pairs are unflagged and non-zero for this to
    test something."""
    config = SimConfig(horizon=STUDY_HORIZON, substeps=2)
    sc = generate_scenarios(ScenarioConfig(count=STUDY_COUNT, seed=3))
    params = SimParams(controller=ControllerParams(mode="smooth", temperature=1.0))
    report = sens.run_study(params, sc, config, STUDY_GAINS, fd_samples=0, per_scenario=True)
    check = report["secant_check"]
    smooth = [m for m in SMOOTH_COUNTERPARTS.values() if m in report["metrics"]]
    informative = 0
    with jax.enable_x64(True):
        p = sens.as_float64(params)
        scen = sens.as_float64(jax.device_get(sc))
        for j, gain in enumerate(STUDY_GAINS):
            lo, hi = param_range(gain)
            g = float(getattr(p.controller.sliding, gain))
            up, down = min(g + 0.05 * (hi - lo), hi), max(g - 0.05 * (hi - lo), lo)
            plus = simulate(sens.with_gains(p, (gain,), np.array([up])), scen, config).metrics
            minus = simulate(sens.with_gains(p, (gain,), np.array([down])), scen, config).metrics
            for name in smooth:
                entry = check[name][gain]
                secant = float(np.mean((np.asarray(getattr(plus, name))
                                        - np.asarray(getattr(minus, name))) / (up - down)))
                np.testing.assert_allclose(secant, entry["secants"][-1], rtol=1e-9, atol=1e-12,
                                           err_msg=(name, gain))
                d = entry["derivative"]
                if entry["rough"]:
                    assert not all(entry["agree"]), (name, gain)
                    continue
                scale = max(abs(d), abs(secant))
                k = report["metrics"].index(name)
                values = np.asarray(report["per_scenario"]["metrics"], float)[:, k]
                if scale <= sens.SECANT_SCALE_FLOOR * np.max(np.abs(values)) / (hi - lo):
                    continue  # both count as zero
                informative += 1
                assert np.sign(d) == np.sign(secant), (name, gain, d, secant)
                assert abs(d - secant) <= sens.SECANT_TOLERANCE * scale, (name, gain, d, secant)
    assert informative >= 4, informative
