"""Experiment B (``jaxslide experiment paper-crowd``): the command end to end on a short run,
its statistics against plain NumPy, its config against configs/crowd.toml, bad flags."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from jaxslide_runtime import qolo

from jaxslide import render
from jaxslide.cli import main
from jaxslide.config import read_toml
from jaxslide.control.modulated_ds import ModulatedDS
from jaxslide.control.velocity_obstacle import VOAssist
from jaxslide.experiments import paper_crowd as exp

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_paper_crowd")

ROOT = Path(__file__).resolve().parents[1]
#: A short run: 2 scenarios per method, 6 s (the adversary meets a straight-driving bumper
#: after 3.1–5.4 s), a 1 fps animation (6 frames).
REPETITIONS, HORIZON, GIF_FPS = 2, 6.0, 1
#: Float tolerance of statistics recomputed from the per-scenario metrics in results.json.
STAT_TOL = 1e-9


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper_crowd") / "out"
    rc = main(["experiment", "paper-crowd", "--out", str(out), "--repetitions", str(REPETITIONS),
               "--horizon", str(HORIZON), "--gif-fps", str(GIF_FPS)])
    assert rc == 0
    return out


@pytest.fixture(scope="module")
def report(run_dir):
    return json.loads((run_dir / "results.json").read_text())


@pytest.mark.slow
def test_results_hold_both_methods_and_the_papers_numbers(report):
    assert set(report["methods"]) == {"mds", "vo"}
    paper = report["paper"]
    assert paper["mds"]["sliding_force_figure"] == [49.18, 11.97]
    assert paper["vo"]["sliding_force_figure"] == [25.88, 8.90]
    assert paper["mds"]["sliding_force_table_ii"] == [54.57, 5.63]
    assert paper["vo"]["sliding_force_table_ii"] == [46.08, 6.97]
    assert paper["mds"]["force_error"] == [9.5, 5.6]
    assert paper["vo"]["force_error"] == [1.0, 6.9]
    assert paper["mds"]["force_error_from_figure"] == pytest.approx(49.18 - 45.0)
    assert paper["vo"]["force_error_from_figure"] == pytest.approx(25.88 - 30.0)
    assert "figure captions" in report["compared_with"]
    assert report["settings"] == {"repetitions": REPETITIONS, "seed": 0, "horizon": HORIZON,
                                  "speed": 0.65, "adversary_fraction": 1.0,
                                  "example": report["settings"]["example"]}
    assert {f["holds"] for f in report["findings"]} <= {True, False, None}
    assert len(report["findings"]) == 8


@pytest.mark.slow
def test_each_method_ran_its_own_planner_and_gains_on_the_same_scenarios(report):
    expected = {"mds": ("modulated_ds", 45.0, ModulatedDS()),
                "vo": ("vo_assist", 30.0, VOAssist())}
    for key, (planner, force_limit, params) in expected.items():
        method = report["methods"][key]
        config = method["config"]
        assert method["planner"] == config["simulation"]["planner"] == planner
        assert config["controller"]["gains"] == {**qolo.PAPER_GAINS, "force_limit": force_limit}
        assert config["controller"]["gains"]["max_contact_speed"] == 0.5
        assert config["planner"] == {f.name: float(getattr(params, f.name))
                                     for f in dataclasses.fields(params)
                                     if not f.metadata.get("static")}
        assert method["summary"]["force_limit"] == force_limit
        assert config["scenarios"]["adversary_fraction"] == 1.0
        assert config["scenarios"]["count"] == REPETITIONS
    mds, vo = (report["methods"][k]["config"] for k in ("mds", "vo"))
    assert mds["scenarios"] == vo["scenarios"]
    assert mds["simulation"]["horizon"] == vo["simulation"]["horizon"] == HORIZON


@pytest.mark.slow
def test_summary_matches_the_per_scenario_metrics(report):
    """The summary's statistics recomputed in plain NumPy from results.json's per-scenario
    metrics (the sliding force pooled over the settled runs by the law of total variance)."""
    for method in report["methods"].values():
        s, p = method["summary"], {k: np.asarray(v, float) if not any(x is None for x in v)
                                   else v for k, v in method["per_scenario"].items()}
        contacted = p["contacted"] > 0.5
        settled = contacted & (p["settled"] > 0.5)
        assert s["scenarios"] == REPETITIONS
        assert s["contacted"] == contacted.sum() and s["settled"] == settled.sum()
        assert s["reached_goal"] == (p["reached_goal"] > 0.5).sum()
        assert s["bystander_contact_scenarios"] == (p["bystander_impulse"] > 0).sum()
        assert s["lateral_deviation"]["mean"] == pytest.approx(p["lateral_deviation"].mean(),
                                                               abs=STAT_TOL)
        if settled.any():
            means, stds = p["mean_force"][settled], p["std_force"][settled]
            pooled = np.sqrt(np.mean(stds**2 + (means - means.mean())**2))
            assert s["sliding_force"]["mean"] == pytest.approx(means.mean(), abs=STAT_TOL)
            assert s["sliding_force"]["std"] == pytest.approx(pooled, abs=STAT_TOL)
            assert s["force_error"]["mean"] == pytest.approx(means.mean() - s["force_limit"],
                                                             abs=STAT_TOL)
            assert s["transient_time"]["mean"] == pytest.approx(
                p["transient_time"][settled].mean(), abs=STAT_TOL)
        post = [x for x, c in zip(method["per_scenario"]["post_contact_deviation"], contacted)
                if c]
        assert all(x is not None and x >= 0.0 for x in post)
        # After the onset the path can only have deviated as far as over the whole run.
        dev = p["lateral_deviation"][contacted]
        assert all(x <= d + 1e-6 for x, d in zip(post, dev))


@pytest.mark.slow
def test_plots_animation_and_run_folders(run_dir, report):
    for name in ("paths.png", "force_vs_time.png"):
        data = (run_dir / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    from PIL import Image

    frames = render.sample_periods(round(HORIZON / qolo.CONTROL_PERIOD), qolo.CONTROL_PERIOD,
                                   GIF_FPS)
    with Image.open(run_dir / "mds_run.gif") as gif:
        assert gif.n_frames == len(frames)
    # The run folders re-simulate with `jaxslide render`: the method's planner and gains.
    for key, planner_type, force_limit in (("mds", ModulatedDS, 45.0), ("vo", VOAssist, 30.0)):
        run = render.load_run(run_dir / "runs" / key).run
        assert run.sim.planner == exp.METHODS[key].planner
        assert isinstance(run.params.planner, planner_type)
        assert float(run.params.controller.sliding.force_limit) == force_limit
        assert run.scenarios.count == REPETITIONS and run.scenarios.adversary_fraction == 1.0
        metrics = json.loads((run_dir / "runs" / key / "metrics.json").read_text())
        ours = report["methods"][key]["per_scenario"]
        assert metrics["per_scenario"] == {k: ours[k] for k in metrics["per_scenario"]}


def test_crowd_scenarios_are_configs_crowd_toml_with_the_adversary_always():
    table = read_toml(ROOT / "configs" / "crowd.toml")["scenarios"]
    ours = exp.CROWD_SCENARIOS
    differ = {k for k in set(table) | set(ours) if table.get(k) != ours.get(k)}
    assert differ == {"count", "seed", "adversary_fraction"}
    assert ours["adversary_fraction"] == 1.0


def test_pooled_force_is_the_std_of_the_pooled_samples():
    rng = np.random.default_rng(3)
    runs = [rng.normal(40.0 + 5.0 * i, 1.0 + i, size=500) for i in range(4)]
    pooled = exp.pooled_force([r.mean() for r in runs], [r.std() for r in runs])
    everything = np.concatenate(runs)
    assert pooled["mean"] == pytest.approx(everything.mean(), abs=STAT_TOL)
    assert pooled["std"] == pytest.approx(everything.std(), abs=STAT_TOL)
    assert pooled["between_runs_std"] == pytest.approx(np.std([r.mean() for r in runs]))
    assert exp.pooled_force([], []) == {"mean": None, "std": None, "n": 0}


def test_line_distance_hand_worked():
    # Line from (0, 0) to (3, 4) (unit direction (0.6, 0.8)): (4, 3) is |4·0.8 − 3·0.6| = 1.4
    # off it, (-3, -4) on it.
    path = np.array([[[4.0, 3.0], [-3.0, -4.0], [0.0, 1.0]]])
    d = exp.line_distance(path, np.zeros((1, 2)), np.array([[3.0, 4.0]]))
    np.testing.assert_allclose(d, [[1.4, 0.0, 0.6]], atol=1e-12)


def _summary(force, error, deviation, bystanders, reached, turn, scenarios=4):
    def stat(x):
        return {"mean": x, "std": 1.0, "n": scenarios}
    return {"sliding_force": stat(force), "force_error": stat(error),
            "max_run_sliding_force": force + 2.0, "bystander_contact_scenarios": bystanders,
            "post_contact_deviation": stat(deviation), "lateral_deviation": stat(deviation),
            "reached_goal": reached, "scenarios": scenarios, "turn_rate_rms": stat(turn)}


def test_findings_as_the_paper_reports_them_all_hold():
    paper_like = {"mds": _summary(54.5, 9.5, 0.2, 0, 4, 0.1),
                  "vo": _summary(31.0, 1.0, 0.5, 0, 4, 0.3)}
    assert [f["holds"] for f in exp.findings(paper_like)] == [True] * 8
    reversed_ = {"mds": _summary(30.0, -9.0, 0.5, 1, 3, 0.3),
                 "vo": _summary(64.0, 12.0, 0.2, 0, 4, 0.1)}  # its largest run: 66 N
    assert [f["holds"] for f in exp.findings(reversed_)] == [False] * 8
    missing = {"mds": {**paper_like["mds"], "sliding_force": {"mean": None}},
               "vo": paper_like["vo"]}
    assert exp.findings(missing)[0]["holds"] is None


def test_repetitions_zero_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["experiment", "paper-crowd", "--out", str(tmp_path / "o"), "--repetitions", "0"])
    assert e.value.code == 2
    assert "--repetitions must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("flags, message", [
    (["--example", "2"], "--example 2: expected a scenario index in [0, 1]"),
    (["--gif-fps", "0"], "--gif-fps 0: expected an integer in [1, 200]"),
    (["--horizon", "-1"], "--horizon -1.0: expected a positive number of seconds"),
    (["--horizon", "1000"], "simulation.horizon"),
])
def test_bad_flags_fail_before_any_work(tmp_path, capsys, flags, message):
    out = tmp_path / "o"
    rc = main(["experiment", "paper-crowd", "--out", str(out), "--repetitions", "2", *flags])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_an_out_that_is_a_file_is_refused(tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("")
    assert main(["experiment", "paper-crowd", "--out", str(afile), "--repetitions", "2"]) == 2
    assert f"--out {afile}: is a file, not a folder" in capsys.readouterr().err
