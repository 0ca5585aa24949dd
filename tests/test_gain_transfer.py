"""Smoke tests of benchmarks/gain_transfer.py (gains across plants): the perturbed plants,
the evaluation and the summary on a tiny batch and a short horizon (one compile)."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxslide.tune.objective import TERMS

ROOT = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("gain_transfer",
                                              ROOT / "benchmarks" / "gain_transfer.py")
gt = importlib.util.module_from_spec(SPEC)
sys.modules["gain_transfer"] = gt
SPEC.loader.exec_module(gt)


def test_perturbed_plants_stay_in_the_plausible_ranges_and_are_seeded():
    center = gt.fitted_units()
    assert set(center) == set(json.loads(gt.CALIBRATION.read_text())["config"]["parameters"])
    a = gt.perturbed_values(center, 0.25, 5, seed=3)
    assert a == gt.perturbed_values(center, 0.25, 5, seed=3)
    assert a != gt.perturbed_values(center, 0.25, 5, seed=4)
    for values in a:
        for name, value in values.items():
            p = gt.PARAMETERS[name]
            assert p.low - 1e-9 <= value <= p.high + 1e-9, (name, value)
            u = float(gt.value_to_unit(p, value))
            assert abs(u - center[name]) <= 0.25 + 1e-9
    # A zero spread gives the fit itself.
    (fit,) = gt.perturbed_values(center, 0.0, 1, seed=0)
    settle = json.loads(gt.PLANT_FILES["settle"].read_text())["plant"]
    np.testing.assert_allclose(fit["servo.speed_bandwidth"],
                               settle["servo"]["speed_bandwidth"], rtol=1e-6)


def test_evaluation_of_two_gain_sets_on_two_plants(tmp_path):
    config = gt.load_tune_config(ROOT / "configs" / "tune.toml")
    import dataclasses
    config = dataclasses.replace(config, run=dataclasses.replace(
        config.run, sim=dataclasses.replace(config.run.sim, horizon=0.3)))
    scenarios = gt.scenario_stream(config, gt.SCENARIO_STREAM, 4)
    variants = gt.plant_variants(config, 0.25, 1, seed=0)
    names = [v["name"] for v in variants]
    assert names[:5] == ["hand-set", "settle", "return", "settle+noise", "settle+lat6"]
    assert {v["latency"] for v in variants} == {3, 1, 6}
    noisy = variants[3]["plant"].sensor
    assert noisy.force_noise == pytest.approx(gt.TABLE_I_FORCE) and noisy.moment_noise == 0.82
    same_latency = [v for v in variants if v["latency"] == 1][:2]  # settle, settle+noise
    sets = gt.gain_sets(gt.HAND_GAINS, None, references=False)
    assert sets["tuned hand-set"]["gains"]["virtual_mass"] == pytest.approx(0.2009, abs=1e-3)
    evaluator = gt.make_evaluator(config)
    rows = {s: [gt.evaluate(evaluator, config, g, v, scenarios) for v in same_latency]
            for s, g in sets.items()}
    for s, rs in rows.items():
        for r in rs:
            assert np.isfinite(r["objective"]), s
            assert set(r["terms"]) == set(TERMS)
            assert set(r["metrics"]) == set(gt.KEY_METRICS)
    # Table I's noise (white, 12.7 N) crosses the paper's F_a = 15 N: the paper's gains react.
    assert rows["paper"][1]["objective"] != rows["paper"][0]["objective"]
    summary = gt.summarise(rows["paper"])
    assert summary["n"] == 2
    o = [r["objective"] for r in rows["paper"]]
    assert summary["objective"]["mean"] == pytest.approx(np.mean(o))
    assert summary["objective"]["std"] == pytest.approx(np.std(o))
    table = gt.format_table(["g"], ["paper"], {"paper": {"g": summary}})
    assert "paper" in table and "±" in table
