"""jaxslide.safety.stats: exact binomial bounds against SciPy, their coverage, streaming
equal to one pass, importance sampling on a Gaussian tail, the paired difference."""

import json

import numpy as np
import pytest
from scipy import stats as sps

from jaxslide.safety.stats import (EVENTS, QUANTITIES, PairedCounts, SafetyChunk,
                                   SafetyCounts, SafetySpec, clopper_pearson,
                                   paired_difference, scenario_grouping)
from tests.conftest import head_on_scenarios

#: Against SciPy's binomtest, which finds the bounds by root-finding on the binomial CDF
#: (to about 3e-8 relative at 17 / 10⁶; the beta quantile solves the tail equation to
#: 1e-13 there: checked against binom.sf / binom.cdf when this was written).
CP_RTOL = 1e-7
#: Float sums folded in another order.
SUM_RTOL = 1e-12
LABELS = (("adult", "static"), ("adult", "adversarial"), ("child", "walking"))
SPEC = SafetySpec(labels=LABELS, parts=("pedestrian", "behaviour"))


def random_chunk(n, seed, weighted=False):
    """Metrics-like results with every event present at a few per cent to a half."""
    rng = np.random.default_rng(seed)
    return SafetyChunk(
        peak_force=rng.gamma(4.0, 40.0, n), time_above_quasi_static=rng.exponential(0.3, n),
        impulse_above_quasi_static=rng.exponential(5.0, n),
        time_above_transient=np.where(rng.random(n) < 0.1, rng.exponential(0.02, n), 0.0),
        impulse_above_transient=rng.exponential(0.5, n),
        sliding_time_above_quasi_static=np.where(rng.random(n) < 0.1,
                                                 rng.exponential(0.2, n), 0.0),
        sliding_impulse_above_quasi_static=rng.exponential(2.0, n),
        bystander_impulse=np.where(rng.random(n) < 0.05, rng.exponential(3.0, n), 0.0),
        hull_contact_time=np.where(rng.random(n) < 0.2, rng.exponential(1.0, n), 0.0),
        bystander_collisions=np.where(rng.random(n) < 0.05, rng.integers(1, 3, n), 0),
        frozen_time=rng.exponential(0.5, n), group=rng.integers(-1, len(LABELS), n),
        weight=rng.exponential(1.0, n) if weighted else None)


def take(chunk, sl):
    return SafetyChunk(**{k: None if v is None else v[sl]
                          for k, v in vars(chunk).items()})


@pytest.mark.parametrize("k,n", [(0, 1), (1, 1), (0, 10), (10, 10), (3, 10), (1, 1000),
                                 (0, 1_000_000), (17, 1_000_000), (999_999, 1_000_000)])
def test_clopper_pearson_matches_scipy(k, n):
    lo, hi = clopper_pearson(k, n)
    ref = sps.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
    assert lo == pytest.approx(ref.low, rel=CP_RTOL, abs=1e-300)
    assert hi == pytest.approx(ref.high, rel=CP_RTOL)
    assert (lo == 0.0) == (k == 0) and (hi == 1.0) == (k == n)


def test_clopper_pearson_vectorised_and_levels():
    k = np.array([[0, 2, 5], [1, 4, 9]])
    lo, hi = clopper_pearson(k, 9, confidence=0.99)
    assert lo.shape == hi.shape == (2, 3)
    for (i, j), kk in np.ndenumerate(k):
        ref = sps.binomtest(int(kk), 9).proportion_ci(confidence_level=0.99, method="exact")
        assert (lo[i, j], hi[i, j]) == pytest.approx((ref.low, ref.high), rel=CP_RTOL)


def test_clopper_pearson_coverage_by_simulation():
    """At least the nominal coverage (CP is conservative) at each true p, n = 25."""
    rng = np.random.default_rng(0)
    reps = 20_000
    for p in (0.01, 0.1, 0.3, 0.5):
        k = rng.binomial(25, p, reps)
        lo, hi = clopper_pearson(k, 25)
        coverage = np.mean((lo <= p) & (p <= hi))
        assert coverage >= 0.95 - 3 * np.sqrt(0.95 * 0.05 / reps), (p, coverage)


@pytest.mark.parametrize("args,match", [
    ((-1, 10), r"k = -1 is outside the allowed range \[0, inf\)"),
    ((11, 10), r"k = 11 is outside the allowed range \[0, n = 10\]"),
    ((0, 0), r"n = 0 is outside the allowed range \[1, inf\)"),
    ((1.5, 10), r"k = 1.5: expected an integer count"),
    ((True, 10), r"k = True: expected integer counts"),
    ((1, 10, 1.0), r"confidence = 1.0 is outside the allowed range \(0, 1\)"),
    ((1, 10, 0.0), r"confidence = 0.0 is outside the allowed range \(0, 1\)")])
def test_clopper_pearson_refuses_bad_input(args, match):
    with pytest.raises(ValueError, match=match):
        clopper_pearson(*args)


def assert_counts_equal(a, b):
    for name in ("n", "events", "histogram"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.peak_max, b.peak_max)
    for name in ("sums", "squares", "w", "w2", "w_events", "w2_events", "w_sums", "w2_sums",
                 "w2_squares", "w_histogram"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=SUM_RTOL,
                                   err_msg=name)
    assert a.weighted == b.weighted


@pytest.mark.parametrize("weighted", [False, True])
def test_chunked_equals_unchunked_and_merge_equals_update(weighted):
    data = random_chunk(300, seed=1, weighted=weighted)
    whole = SafetyCounts.empty(SPEC).update(data)
    for size in (1, 7, 300):
        acc = SafetyCounts.empty(SPEC)
        for start in range(0, 300, size):
            acc = acc.update(take(data, slice(start, start + size)))
        assert_counts_equal(acc, whole)
    left = SafetyCounts.empty(SPEC).update(take(data, slice(0, 123)))
    right = SafetyCounts.empty(SPEC).update(take(data, slice(123, 300)))
    assert_counts_equal(left.merge(right), whole)
    assert_counts_equal(right.merge(left), whole)
    # the direct counts, per group and overall, against a plain NumPy reading of the events
    res = whole.result()
    json.dumps(res)
    assert res["overall"]["n"] == 300
    x = data.events(SPEC)
    transient = (data.peak_force > 260.0) | (data.time_above_transient > 0)
    np.testing.assert_array_equal(x[:, EVENTS.index("transient")], transient)
    for event, expected in (("quasi_static", data.time_above_quasi_static > 0.5),
                            ("sliding", data.sliding_time_above_quasi_static > 0),
                            ("bystander", data.bystander_collisions > 0),
                            ("hull", data.hull_contact_time > 0),
                            ("frozen", data.frozen_time > 1.0)):
        assert 0 < expected.sum() < expected.size, event  # the data exercise both outcomes
        np.testing.assert_array_equal(x[:, EVENTS.index(event)], expected, err_msg=event)
    for b, entry in enumerate(res["groups"]):
        sel = data.group == b
        assert entry["labels"] == dict(zip(SPEC.parts, LABELS[b]))
        assert entry["n"] == sel.sum()
        for i, e in enumerate(EVENTS):
            assert entry["events"][e]["count"] == x[sel, i].sum()
            lo, hi = clopper_pearson(int(x[sel, i].sum()), int(sel.sum()))
            assert (entry["events"][e]["lo"], entry["events"][e]["hi"]) == (lo, hi)
        assert entry["exposure"]["frozen_time"]["mean"] == pytest.approx(
            data.frozen_time[sel].mean(), rel=SUM_RTOL)
        assert entry["peak_force"]["max"] == data.peak_force[sel].max()
        assert sum(entry["peak_force"]["counts"]) == sel.sum()
    adult = res["marginals"]["pedestrian"][0]
    assert adult["labels"] == {"pedestrian": "adult"}
    assert adult["n"] == np.isin(data.group, [0, 1]).sum()
    assert res["overall"]["peak_force"]["tail"][0] == 1.0
    # a pooled grid over both conditions is the groups themselves, in the same order
    grid = whole.pooled(("pedestrian", "behaviour"))
    assert [g["labels"] for g in grid] == [dict(zip(SPEC.parts, lab)) for lab in
                                           [(p, b) for p in ("adult", "child")
                                            for b in ("static", "adversarial", "walking")]]
    cells = {tuple(g["labels"].values()): g for g in grid}
    for entry in res["groups"]:
        assert cells[tuple(entry["labels"].values())]["events"] == entry["events"]
    assert sum(g["n"] for g in grid) == res["overall"]["n"] - (data.group < 0).sum()
    with pytest.raises(ValueError, match="not conditions"):
        whole.pooled(("speed",))
    assert ("weighted" in res["overall"]) == weighted


def test_unit_weights_give_the_plain_fractions():
    data = random_chunk(200, seed=2)
    ones = SafetyChunk(**{**vars(data), "weight": np.ones(200)})
    res = SafetyCounts.empty(SPEC).update(ones).result()["overall"]
    for e in EVENTS:
        assert res["weighted"]["events"][e]["estimate"] == pytest.approx(
            res["events"][e]["fraction"], rel=1e-12)
        p = res["events"][e]["fraction"]
        assert res["weighted"]["events"][e]["se"] == pytest.approx(
            np.sqrt(p * (1 - p) / 200), rel=1e-9)
    assert res["weighted"]["ess"] == pytest.approx(200.0)
    # with unit weights the effective counts are the counts: Clopper-Pearson exactly
    for e in EVENTS:
        w, plain = res["weighted"]["events"][e], res["events"][e]
        assert (w["lo"], w["hi"]) == pytest.approx((plain["lo"], plain["hi"]), rel=1e-9,
                                                   abs=1e-15)


def test_weighted_bounds_of_an_event_never_drawn():
    """No exceedance among weighted draws: the upper bound is Clopper-Pearson's at k = 0 with
    n the effective sample size, 1 - (α/2)^(1/ESS), not a point at 0."""
    data = random_chunk(300, seed=4, weighted=True)
    none = SafetyChunk(**{**vars(data), "bystander_collisions": np.zeros(300)})
    res = SafetyCounts.empty(SPEC).update(none).result()["overall"]["weighted"]
    entry = res["events"]["bystander"]
    assert entry["estimate"] == 0.0 and entry["lo"] == 0.0
    assert entry["hi"] == pytest.approx(1 - 0.025 ** (1 / res["ess"]), rel=1e-9)
    assert 0 < res["ess"] < 300


def gaussian_tail_chunk(x, w):
    """X > 3 as a transient exceedance (peak above 260 N), (X - 3)⁺ as its impulse."""
    zero = np.zeros_like(x)
    return SafetyChunk(peak_force=260.0 + 50.0 * (x - 3.0), time_above_quasi_static=zero,
                       impulse_above_quasi_static=zero, time_above_transient=zero,
                       impulse_above_transient=np.maximum(x - 3.0, 0.0),
                       sliding_time_above_quasi_static=zero,
                       sliding_impulse_above_quasi_static=zero,
                       bystander_impulse=zero, hull_contact_time=zero,
                       bystander_collisions=zero, frozen_time=zero,
                       group=np.zeros(x.shape, int), weight=w)


def test_importance_weights_unbiased_on_a_gaussian_tail():
    """P(X > 3) and E[(X - 3)⁺] for X ~ N(0, 1), drawn from the defensive mixture
    q = ½ N(0, 1) + ½ N(3, 1) (weights φ(x)/q(x) <= 2; a pure shifted proposal N(3, 1) has
    weights of variance e⁹ and its self-normalised estimate is dominated by a few draws):
    each seed's interval holds the exact value, their mean is unbiased within its standard
    error, and the interval is far narrower than plain sampling's of the same size."""
    exact_p = sps.norm.sf(3.0)
    exact_m = sps.norm.pdf(3.0) - 3.0 * sps.norm.sf(3.0)
    spec = SafetySpec(labels=("all",))
    estimates, ses = [], []
    for seed in range(8):
        rng = np.random.default_rng(100 + seed)
        acc = SafetyCounts.empty(spec)
        for _ in range(4):  # streamed in chunks
            x = rng.normal(np.where(rng.random(500) < 0.5, 0.0, 3.0), 1.0)
            w = sps.norm.pdf(x) / (0.5 * sps.norm.pdf(x) + 0.5 * sps.norm.pdf(x - 3.0))
            acc = acc.update(gaussian_tail_chunk(x, w))
        res = acc.result()["overall"]["weighted"]
        ev = res["events"]["transient"]
        assert ev["lo"] <= exact_p <= ev["hi"], (seed, ev, exact_p)
        m = res["exposure"]["impulse_above_transient"]
        assert abs(m["mean"] - exact_m) < 2.5 * m["se"], (seed, m, exact_m)
        assert 500 < res["ess"] < 2000
        estimates.append(ev["estimate"])
        ses.append(ev["se"])
    assert abs(np.mean(estimates) - exact_p) < 3 * np.mean(ses) / np.sqrt(len(ses))
    plain_lo, plain_hi = clopper_pearson(round(exact_p * 2000), 2000)
    assert plain_hi - plain_lo > 5 * (ev["hi"] - ev["lo"])


def test_paired_difference_toy_case():
    # identical gain sets: estimate 0 inside a narrow interval
    d, lo, hi = paired_difference(30, 0, 0, 970)
    assert d == 0.0 and lo < 0.0 < hi and hi - lo < 0.01
    # A exceeds on 12 scenarios B does not, B on 2 A does not
    d, lo, hi = paired_difference(5, 12, 2, 981)
    assert d == pytest.approx(0.010) and 0.0 < lo < d < hi
    # swapping A and B mirrors the interval
    d2, lo2, hi2 = paired_difference(5, 2, 12, 981)
    assert (d2, lo2, hi2) == pytest.approx((-d, -hi, -lo), abs=1e-15)
    # few discordant pairs among 1000: a narrow interval, although each fraction is ~4 %
    d, lo, hi = paired_difference(40, 3, 1, 956)
    assert hi - lo < 0.02 < 2 * (clopper_pearson(43, 1000)[1] - clopper_pearson(43, 1000)[0])
    with pytest.raises(ValueError, match=r"n11 \+ n10 \+ n01 \+ n00 = 0"):
        paired_difference(0, 0, 0, 0)
    with pytest.raises(ValueError, match=r"n01 = -2 is outside the allowed range"):
        paired_difference(1, 1, -2, 5)


def test_paired_difference_coverage_by_simulation():
    rng = np.random.default_rng(3)
    probs = np.array([0.03, 0.06, 0.02, 0.89])  # both, only A, only B, neither
    reps = 5000
    cells = rng.multinomial(200, probs, reps)
    _, lo, hi = paired_difference(*cells.T)
    true = probs[1] - probs[2]
    coverage = np.mean((lo <= true) & (true <= hi))
    assert 0.93 <= coverage <= 0.98, coverage


def test_paired_counts_stream():
    a = random_chunk(250, seed=4)
    b = SafetyChunk(**{**vars(a), "peak_force": a.peak_force * 0.8,
                       "time_above_transient": np.zeros(250)})
    acc = PairedCounts.empty(SPEC)
    for start in range(0, 250, 7):
        sl = slice(start, start + 7)
        acc = acc.update(take(a, sl), take(b, sl))
    whole = PairedCounts.empty(SPEC).update(a, b)
    np.testing.assert_array_equal(acc.table, whole.table)
    ev = whole.result()["overall"]["events"]["transient"]
    xa, xb = a.events(SPEC)[:, 0], b.events(SPEC)[:, 0]
    assert ev["only_b"] == 0 and ev["only_a"] == (xa & ~xb).sum()
    assert ev["difference"] == pytest.approx(xa.mean() - xb.mean())
    assert ev["lo"] > 0.0
    with pytest.raises(ValueError, match="same scenarios"):
        acc.update(a, take(b, slice(0, 10)))


@pytest.mark.parametrize("change,match", [
    ({"group": np.full(5, 3)}, r"group = 3 is outside the allowed range \[-1, 3\)"),
    ({"group": np.full(5, -2)}, r"group = -2 is outside the allowed range \[-1, B\)"),
    ({"weight": -np.ones(5)}, r"weight = -1.0 is outside the allowed range \[0, inf\)"),
    ({"frozen_time": np.zeros(4)}, r"frozen_time: expected shape \(5,\)"),
    ({"hull_contact_time": np.full(5, np.nan)}, r"hull_contact_time: non-finite value nan"),
    ({"group": np.zeros(5)}, r"group: expected integer bins")])
def test_bad_chunks_refused(change, match):
    with pytest.raises(ValueError, match=match):
        SafetyCounts.empty(SPEC).update(SafetyChunk(**{**vars(random_chunk(5, 0)), **change}))


def test_bad_specs_refused():
    with pytest.raises(ValueError, match=r"confidence = 1.5 is outside the allowed range"):
        SafetySpec(labels=("a",), confidence=1.5)
    with pytest.raises(ValueError, match=r"quasi_static_grace = -0.1 is outside"):
        SafetySpec(labels=("a",), quasi_static_grace=-0.1)
    with pytest.raises(ValueError, match="peak_edges"):
        SafetySpec(labels=("a",), peak_edges=(0.0, 10.0, 5.0))
    with pytest.raises(ValueError, match="different specs"):
        SafetyCounts.empty(SPEC).merge(SafetyCounts.empty(SafetySpec(labels=("a",))))
    assert len(QUANTITIES) == 9


def test_scenario_grouping_gives_every_chunk_the_same_groups():
    """Pedestrian type × behaviour, all six combinations whatever a chunk holds."""
    a = scenario_grouping(head_on_scenarios([0.5, 1.0], ped_type="child"))
    b = scenario_grouping(head_on_scenarios([0.7], behaviour="walking"))
    spec = SafetySpec.from_grouping(a)
    assert spec == SafetySpec.from_grouping(b) and spec.size == 6
    assert spec.parts == ("pedestrian", "behaviour")
    assert spec.labels[a.index[0]] == ("child", "static")
    assert spec.labels[b.index[0]] == ("adult", "walking")
