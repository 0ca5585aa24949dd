"""Smoke runs of the benchmark scripts (``benchmarks/*.py``, small sizes): each writes its JSON,
whose fields are checked against each other; the pieces they share with the library are
checked against it or by hand."""

import json
import os
import subprocess
import sys
import tarfile
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

#: Two values of one report (or of a report and its --rescore), as written to JSON.
REPORT_ATOL = 1e-5


def run_benchmark(script: str, *args, timeout: float = 300, drop_env=()):
    """``python benchmarks/<script> args`` from the repository root, output captured;
    ``drop_env``: environment variables not passed on."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for name in drop_env:
        env.pop(name, None)
    return subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), *map(str, args)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_bench_sim_quick_writes_the_json(tmp_path):
    out = tmp_path / "bench.json"
    proc = run_benchmark("bench_sim.py", "--quick", "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())

    assert {"platform", "device_kind", "cpu_count"} <= set(report["device"])
    assert {"python", "jax", "jaxlib", "numpy"} <= set(report["versions"])
    assert report["config"]["horizon"] == 0.5 and report["config"]["control_steps"] == 100
    assert {"substeps", "latency"} <= set(report["config"])
    assert report["peak_memory_source"] in ("device_peak_bytes_in_use", "process_peak_rss")
    assert [r["batch"] for r in report["results"]] == [1, 64]
    for row in report["results"]:
        for key in ("forward_steps_per_s", "grad_steps_per_s", "compile_s", "grad_compile_s",
                    "peak_memory_mb"):
            assert isinstance(row[key], float) and row[key] > 0, (row["batch"], key, row[key])
        assert row["grad_finite"] is True
    assert report["baseline_steps_per_s"] > 0
    assert report["speedup_vs_baseline"] > 0
    assert "batch" in proc.stdout and "baseline" in proc.stdout


#: Two throughputs of one report recomputed from its own fields (rounding of the JSON floats).
RATE_RTOL = 1e-9


def test_bench_sim_mjx_quick_times_mjx_and_the_c_rows(tmp_path):
    """``--backend mjx --quick``: the MJX rows, the two MuJoCo C rows in both units (2 sub-steps
    per control period, so the conversion is not the identity) and the ratios, each consistent
    with the fields it is computed from. Gradient off: its compile alone takes minutes on the
    CI CPU (the benchmark's own JSON run covers it)."""
    out = tmp_path / "bench_mjx.json"
    proc = run_benchmark("bench_sim.py", "--backend", "mjx", "--quick", "--batches", 2,
                         "--horizon", 0.1, "--substeps", 2, "--repeats", 1, "--no-grad",
                         "--c-count", 2, "--c-horizon", 0.05, "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    assert report["config"]["backends"] == ["mjx"] and report["config"]["substeps"] == 2
    assert {"mujoco", "mujoco_mjx"} <= set(report["versions"])
    assert "baseline" not in report and "mjx_over_planar" not in report["ratios"]
    (row,) = report["backends"]["mjx"]["results"]
    assert report["results"] == [row] and row["batch"] == 2 and row["grad_steps_per_s"] is None
    assert report["config"]["control_steps"] == 20
    np.testing.assert_allclose(row["forward_steps_per_s"], 2 * 20 / row["forward_s"],
                               rtol=RATE_RTOL)

    c = report["c_baseline"]
    assert (c["scenarios"], c["control_steps"], c["substeps"]) == (2, 10, 2)
    assert c["timestep"] == 0.005 / 2
    for name in ("mujoco_plant_step", "mj_step_frozen"):
        r = c[name]
        assert r["finite"] is True and r["seconds"] > 0, name
        np.testing.assert_allclose(r["steps_per_s"], 2 * 10 / r["seconds"], rtol=RATE_RTOL)
        np.testing.assert_allclose(r["substeps_per_s"], 2 * r["steps_per_s"], rtol=RATE_RTOL)
    (ratio,) = report["ratios"]["mjx_over_c"]
    for name in ("mujoco_plant_step", "mj_step_frozen"):
        np.testing.assert_allclose(ratio[f"forward_over_{name}"],
                                   row["forward_steps_per_s"] / c[name]["steps_per_s"],
                                   rtol=RATE_RTOL)
    assert "mujoco_plant_step" in proc.stdout and "mjx_over_c" in proc.stdout


def test_bench_sim_crowd_quick_times_8_pedestrians_against_1(tmp_path):
    """``--crowd --quick --planners linear_ds,modulated_ds``: each batch timed on the
    single-pedestrian scenarios and on configs/crowd.toml's crowd scenarios (8 pedestrians)
    with each planner, same batches and horizon; the ratios are each planner's crowd rows'
    throughput over the single rows', the linear DS's also under the key of the reports before
    --planners. Gradient off (its compiles triple the run; the JSON run covers it, the
    gradient ratio is checked by hand below)."""
    from jaxslide.control.modulated_ds import ModulatedDS

    out = tmp_path / "bench_crowd.json"
    proc = run_benchmark("bench_sim.py", "--crowd", "--quick", "--batches", 3, "--horizon",
                         0.1, "--repeats", 1, "--baseline-count", 2, "--no-grad",
                         "--planners", "linear_ds,modulated_ds", "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    crowd = report["crowd"]
    assert (crowd["pedestrians"], crowd["single_pedestrians"]) == (8, 1)
    assert "crowd.toml" in crowd["scenarios"] and crowd["planner"] == "linear_ds"
    assert crowd["planners"] == ["linear_ds", "modulated_ds"]
    assert crowd["single_planner"] == "linear_ds"
    # configs/crowd.toml has no [planner] table: each planner's defaults, all recorded.
    mds = crowd["planner_params"]["modulated_ds"]
    assert mds["source"] == "defaults of ModulatedDS"
    assert mds["values"]["safety_margin"] == ModulatedDS().safety_margin
    assert mds["values"]["tail_effect"] is False
    planar = report["backends"]["planar"]
    assert crowd["results"] == planar["crowd_results"] \
        == planar["crowd_results_by_planner"]["linear_ds"]
    assert crowd["results_by_planner"] == planar["crowd_results_by_planner"]
    avoiding = crowd["results_by_planner"]["modulated_ds"]
    assert [r["batch"] for r in avoiding] == [3] and avoiding[0]["forward_steps_per_s"] > 0
    # The avoiding planner's rows are its own: another compile, another time.
    assert avoiding[0]["forward_s"] != crowd["results"][0]["forward_s"]
    (mds_ratio,) = report["ratios"]["planar_crowd_modulated_ds_over_single"]
    np.testing.assert_allclose(mds_ratio["forward"], avoiding[0]["forward_steps_per_s"]
                               / report["results"][0]["forward_steps_per_s"], rtol=RATE_RTOL)
    assert report["ratios"]["planar_crowd_linear_ds_over_single"] \
        == report["ratios"]["planar_crowd_over_single"]
    assert "crowd modulated_ds" in proc.stdout
    assert [r["batch"] for r in crowd["results"]] == [r["batch"] for r in report["results"]] \
        == [3]
    assert report["config"]["control_steps"] == 20
    for single, many in zip(report["results"], crowd["results"]):
        b = many["batch"]
        np.testing.assert_allclose(many["forward_steps_per_s"], b * 20 / many["forward_s"],
                                   rtol=RATE_RTOL)
        assert many["grad_steps_per_s"] is None and single["forward_steps_per_s"] > 0
    ratio = report["ratios"]["planar_crowd_over_single"]
    assert [r["batch"] for r in ratio] == [3]
    for r, single, many in zip(ratio, report["results"], crowd["results"]):
        np.testing.assert_allclose(r["forward"], many["forward_steps_per_s"]
                                   / single["forward_steps_per_s"], rtol=RATE_RTOL)
        assert r["grad"] is None
    assert report["baseline_steps_per_s"] > 0  # the single-pedestrian report is all there
    assert "crowd" in proc.stdout and "planar_crowd_over_single" in proc.stdout


def test_bench_sim_crowd_ratios_by_hand():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_sim import ratios

    def row(batch, forward, grad):
        return {"batch": batch, "forward_steps_per_s": forward, "grad_steps_per_s": grad}

    backends = {"planar": {"results": [row(8, 100.0, 10.0), row(16, 200.0, 20.0)],
                           "crowd_results": [row(8, 50.0, 2.0), row(16, 40.0, None)]}}
    assert ratios(backends, None) == {"planar_crowd_over_single": [
        {"batch": 8, "forward": 0.5, "grad": 0.2}, {"batch": 16, "forward": 0.2, "grad": None}]}
    del backends["planar"]["crowd_results"]
    assert ratios(backends, None) == {}  # without --crowd: no crowd ratio
    # One ratio per planner, each over the same single-pedestrian rows.
    backends["planar"]["crowd_results_by_planner"] = {
        "vo_assist": [row(8, 25.0, 1.0)], "modulated_ds": [row(16, 100.0, 5.0)]}
    assert ratios(backends, None) == {
        "planar_crowd_vo_assist_over_single": [{"batch": 8, "forward": 0.25, "grad": 0.1}],
        "planar_crowd_modulated_ds_over_single": [{"batch": 16, "forward": 0.5,
                                                   "grad": 0.25}]}


def test_bench_sim_refuses_bad_planner_flags_before_any_work(capsys):
    """--planners: unknown, empty, repeated, or without --crowd; each refused by the parser
    (before any scenario is drawn) naming the flag, the value and the choices."""
    import pytest

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_sim import parse_args

    for argv, message in (
            (["--crowd", "--planners", "linear_ds,bogus"], ("--planners 'linear_ds,bogus': "
             "unknown bogus; give a comma list of ['linear_ds', 'modulated_ds', 'vo_assist']")),
            (["--crowd", "--planners", ","], "--planners '': empty"),
            (["--crowd", "--planners", "vo_assist,vo_assist"], "a planner is named twice"),
            (["--planners", "vo_assist"], "--planners 'vo_assist': only used with --crowd")):
        with pytest.raises(SystemExit) as exit_:
            parse_args(argv)
        assert exit_.value.code == 2
        assert message in capsys.readouterr().err, argv
    args = parse_args(["--crowd", "--planners", "vo_assist, linear_ds"])
    assert args.planners == ["vo_assist", "linear_ds"]
    assert set(args.planner_params) == {"vo_assist", "linear_ds"}


def test_bench_sim_crowd_planner_params_from_the_planner_table(tmp_path):
    """A crowd config's [planner] table sets the parameters of the planner its [simulation]
    names (checked against that planner's fields); the other planners keep their
    defaults; a bad field is an error naming the file and the field."""
    import pytest

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_sim import crowd_planner_params

    from jaxslide.control.linear_ds import LinearDS
    from jaxslide.control.modulated_ds import ModulatedDS
    from jaxslide.control.velocity_obstacle import VOAssist
    from jaxslide.validate import ConfigError

    config = tmp_path / "crowd.toml"
    config.write_text('[simulation]\nplanner = "modulated_ds"\n'
                      '[planner]\nsafety_margin = 0.25\nreactivity = 2\n')
    out = crowd_planner_params(["modulated_ds", "vo_assist", "linear_ds"], config)
    assert out["modulated_ds"] == (ModulatedDS(safety_margin=0.25, reactivity=2.0),
                                   "configs/crowd.toml [planner]")
    assert out["vo_assist"] == (VOAssist(), "defaults of VOAssist")
    assert out["linear_ds"] == (LinearDS(), "defaults of LinearDS")
    # Without [simulation] planner the table is the linear DS's.
    config.write_text("[planner]\ngain = 0.5\n")
    assert crowd_planner_params(["linear_ds"], config)["linear_ds"][0] == LinearDS(gain=0.5)
    config.write_text("[planner]\nsafety_margin = 0.25\n")
    with pytest.raises(ConfigError, match="crowd.toml.*safety_margin"):
        crowd_planner_params(["linear_ds"], config)


def test_bench_sim_refuses_bad_backend_flags_before_any_work():
    bad = run_benchmark("bench_sim.py", "--backend", "planar,bogus", timeout=120)
    assert bad.returncode != 0
    assert "--backend 'planar,bogus'" in bad.stderr and "unknown bogus" in bad.stderr
    assert "'mjx'" in bad.stderr and "'planar'" in bad.stderr  # what is allowed
    bad = run_benchmark("bench_sim.py", "--backend", "mjx", "--c-count", 0, timeout=120)
    assert bad.returncode != 0 and "--c-count 0" in bad.stderr


def test_bench_sim_ratios_by_hand():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_sim import ratios

    def row(batch, forward, grad):
        return {"batch": batch, "forward_steps_per_s": forward, "grad_steps_per_s": grad}

    backends = {"planar": {"results": [row(8, 100.0, 10.0), row(16, 200.0, 20.0)]},
                "mjx": {"results": [row(8, 25.0, 1.0), row(32, 50.0, None)]}}
    c_rows = {"mujoco_plant_step": {"steps_per_s": 5.0}, "mj_step_frozen": {"steps_per_s": 50.0}}
    out = ratios(backends, c_rows)
    # Only batches both backends ran are paired; a missing gradient gives None.
    assert out["mjx_over_planar"] == [{"batch": 8, "forward": 0.25, "grad": 0.1}]
    assert out["mjx_over_c"] == [
        {"batch": 8, "forward_over_mujoco_plant_step": 5.0, "forward_over_mj_step_frozen": 0.5},
        {"batch": 32, "forward_over_mujoco_plant_step": 10.0, "forward_over_mj_step_frozen": 1.0}]
    assert out["planar_over_c"][1]["forward_over_mujoco_plant_step"] == 40.0
    assert "planar_over_planar" not in out
    assert ratios(backends, None).keys() == {"mjx_over_planar"}


def test_bench_sim_time_samples_after_a_long_warmup_times_one_call():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_sim import time_samples

    calls = []

    def fn():
        calls.append(None)
        time.sleep(0.02)
        return np.zeros(())

    assert len(time_samples(fn, repeats=3, warmup=1)) == 3 and len(calls) == 4
    calls.clear()
    samples = time_samples(fn, repeats=3, warmup=1, long_call=0.01)
    assert len(samples) == 1 and len(calls) == 2 and samples[0] >= 0.02
    calls.clear()
    assert len(time_samples(fn, repeats=2, warmup=0, long_call=0.01)) == 2 and len(calls) == 2


def test_bench_estimator_quick_writes_the_json(tmp_path):
    out = tmp_path / "bench_estimator.json"
    proc = run_benchmark("bench_estimator.py", "--quick", "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    assert {"platform", "device_kind", "cpu_count"} <= set(report["device"])
    assert {"jax", "flax"} <= set(report["versions"])
    names = {r["name"] for r in report["results"]}
    assert {"lstm_jax_batched", "lstm_jax_single", "lstm_numpy_runtime"} <= names
    for row in report["results"]:
        assert row["us_per_sample"] > 0 and row["samples_per_s"] > 0, row
    assert [r["name"] for r in report["loop"]] == ["loop_ideal", "loop_lstm"]
    assert all(r["steps_per_s"] > 0 for r in report["loop"])
    expected = "lstm_litert" if "lstm_litert" in names else "lstm_numpy_runtime"
    assert report["baseline"]["name"] == expected
    assert all(r["speedup_vs_baseline_per_sample"] > 0 for r in report["results"])


@pytest.mark.slow
def test_bench_tune_quick_writes_the_json(tmp_path):
    out = tmp_path / "bench_tune.json"
    proc = run_benchmark("bench_tune.py", "--quick", "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    assert {"platform", "device_kind"} <= set(report["device"])
    (row,) = report["seeds"]
    for method in ("adam", "cmaes"):
        run = row[method]
        assert run["rollouts"] > 0 and run["curve"][0]["rollouts"] == 0
        best = [p["best_held_out"] for p in run["curve"]]
        assert best == sorted(best, reverse=True)  # best-so-far never increases
    screened = (report["config"]["screen"] + 1) * 4  # both start from the same screen
    assert row["cmaes"]["rollouts"] == screened + 1 * 4 * 4
    assert row["adam"]["rollouts"] == screened + 2 * 4
    test = row["test"]
    assert all(np.isfinite(test[k]) for k in ("start", "adam", "cmaes"))
    # Adam's selection on the test set, at each evaluation that changed it (the start first),
    # paired with CMA-ES's final gains: difference = its objective - CMA-ES's.
    improved = [p for p in row["adam"]["curve"] if p["improved"]]
    assert [c["rollouts"] for c in test["adam_curve"]] == [p["rollouts"] for p in improved]
    assert test["adam_curve"][0]["rollouts"] == 0
    assert improved[-1]["gains"] == row["adam"]["best_gains"]  # the last change: the result
    assert abs(test["adam_curve"][0]["objective"] - test["start"]) < REPORT_ATOL
    for c in test["adam_curve"]:
        assert abs(c["difference"] - (c["objective"] - test["cmaes"])) < REPORT_ATOL
        assert np.isfinite(c["standard_error"]) and c["standard_error"] >= 0

    # --rescore on the same test set (same seed and size) redoes that comparison exactly.
    again = tmp_path / "rescore.json"
    proc = run_benchmark("bench_tune.py", "--quick", "--rescore", out, "--json", again)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (redone,) = json.loads(again.read_text())["seeds"]
    assert redone["seed"] == row["seed"]
    for key in ("start", "adam", "cmaes"):
        assert abs(redone["test"][key] - test[key]) < REPORT_ATOL, key
    assert [c["rollouts"] for c in redone["test"]["adam_curve"]] == \
        [c["rollouts"] for c in test["adam_curve"]]
    # A report made at another horizon is refused, naming both.
    proc = run_benchmark("bench_tune.py", "--rescore", out, timeout=120)
    assert proc.returncode != 0 and "horizon 1.0 s, this config 10.0 s" in proc.stderr


def test_bench_sim_splits_batches_over_two_cpu_devices(tmp_path):
    out = tmp_path / "bench2.json"
    proc = run_benchmark("bench_sim.py", "--quick", "--no-grad", "--devices", 2, "--json", out,
                         drop_env=("XLA_FLAGS",))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    assert report["config"]["mesh_devices"] == 2
    assert all(r["forward_steps_per_s"] > 0 for r in report["results"])
    bad = run_benchmark("bench_sim.py", "--quick", "--devices", 0, timeout=120,
                        drop_env=("XLA_FLAGS",))
    assert bad.returncode != 0 and "--devices 0" in bad.stderr


def test_bench_tune_paired_comparison_by_hand():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from bench_tune import paired

    # d = (1, 0, 1, -1): mean 0.25, sample std sqrt(2.75 / 3), SE = std / 2.
    result = paired([1.0, 2.0, 3.0, 4.0], [0.0, 2.0, 2.0, 5.0])
    assert result["objective"] == 2.5 and result["difference"] == 0.25
    assert abs(result["standard_error"] - np.sqrt(2.75 / 3) / 2) < 1e-12


#: gradient_quality's NumPy clip against the tuner's clipped gradient (float32, forward mode).
CLIP_RTOL, CLIP_ATOL = 1e-4, 1e-7


def test_gradient_quality_clip_is_the_tuners_clipped_gradient():
    import jax
    import jax.numpy as jnp

    from jaxslide.config import tune_config_from_dict
    from jaxslide.control.sliding_ds import SlidingDSGains
    from jaxslide.tune import gains as gain_map
    from jaxslide.tune.gradient import clipped_gradient
    from jaxslide.tune.objective import eval_sim, make_objective, training_params
    from jaxslide.tune.streams import minibatch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from gradient_quality import clip_mean

    config = tune_config_from_dict({"simulation": {"horizon": 2.0},
                                          "scenarios": {"count": 8, "seed": 2},
                                          "tune": {"scenario_clip": 0.5}})
    scenarios = minibatch(config, 0)
    z = jnp.asarray(gain_map.to_unconstrained(SlidingDSGains(), config.settings.gains))
    params, sim = training_params(config), eval_sim(config)
    _, g = jax.jit(clipped_gradient(config, params, sim))(z, scenarios)
    f = make_objective(config, params, sim)
    jac = np.asarray(jax.jit(jax.jacfwd(lambda z: f(z, scenarios)[1][0]))(z), float)
    norm = np.linalg.norm(jac, axis=1)
    assert np.any(norm > np.quantile(norm, 0.5) * (1 + 1e-6))  # the clip is active
    np.testing.assert_allclose(clip_mean(jac, 0.5), np.asarray(g), rtol=CLIP_RTOL,
                               atol=CLIP_ATOL)
    np.testing.assert_allclose(clip_mean(jac, 1.0), jac.mean(axis=0), rtol=1e-12)


@pytest.mark.slow
def test_gradient_quality_writes_the_json(tmp_path):
    out = tmp_path / "gq.json"
    proc = run_benchmark("gradient_quality.py", "--count", 4, "--batches", 2, "--horizon", 0.5,
                         "--points", "2,0.5,45,0.5", "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (point,) = json.loads(out.read_text())["points"]
    assert set(point["estimates"]) == {"plain mean", "clip 0.9", "clip 0.5"}
    for e in point["estimates"].values():
        assert len(e["batch_cosines_exact"]) == 2 and abs(e["cosine_exact"]) <= 1 + 1e-9
    # --values-only: the same objectives, nothing else.
    proc = run_benchmark("gradient_quality.py", "--count", 4, "--horizon", 0.5, "--values-only",
                         "--points", "2,0.5,45,0.5", "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (values,) = json.loads(out.read_text())["points"]
    assert set(values) == {"gains", "objective_exact", "objective_smooth"}
    assert values["objective_exact"] == point["objective_exact"]


def test_compare_outputs_finds_every_difference_and_maps_the_renamed_terms(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from compare_outputs import differences, main

    before = {"terms": {"transient_time": 1.0}, "metrics": {"transient_time": 2.0},
              "seconds": 3.0, "rows": [1.0, 2.0]}
    after = {"terms": {"out_of_band_time": 1.0}, "metrics": {"transient_time": 2.0},
             "seconds": 9.0, "rows": [1.0, 2.0]}
    assert differences(before, after, "r", 0.0) == []  # renamed term matched, timing skipped
    after["metrics"]["transient_time"] = 2.0 + 1e-12
    after["rows"].append(3.0)
    assert differences(before, after, "r", 0.0) == [
        "r.metrics.transient_time: 2.0 vs 2.000000000001", "r.rows: a list of 2 before, 3 after"]
    assert differences({"a": 1.0}, {"a": 1.0 + 1e-9}, "r", 1e-6) == []
    for name, tree in (("before", before), ("after", after)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "x.json").write_text(json.dumps(tree))
    assert main([str(tmp_path / "before"), str(tmp_path / "after")]) == 1
    assert main([str(tmp_path / "before"), str(tmp_path / "before")]) == 0


@pytest.mark.slow
def test_gpu_suite_quick_runs_the_chosen_steps_and_packs_them(tmp_path):
    """benchmarks/gpu_suite.sh at toy sizes (QUICK=1) on three of its steps (ONLY): each writes
    its log ending in its exit status and its JSON at the quick batches; the unchosen steps
    leave nothing; the archive (PACK) holds every step's log; the tuning runs are timed."""
    out, pack = tmp_path / "suite", tmp_path / "suite.tgz"
    env = {**os.environ, "QUICK": "1", "ONLY": "forward forward_before tune",
           "PACK": str(pack), "PYTHON": sys.executable}
    proc = subprocess.run(["bash", str(ROOT / "benchmarks" / "gpu_suite.sh"), str(out),
                           str(ROOT)], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    steps = ("forward", "forward_before", "tune_cold", "tune_warm")
    for name in steps:
        assert (out / f"{name}.log").read_text().splitlines()[-1] == f"{name}: exit 0"
    for name in ("forward", "forward_before"):
        report = json.loads((out / f"{name}.json").read_text())
        assert [r["batch"] for r in report["results"]] == [64, 128]
        assert report["config"]["horizon"] == 0.1
    assert "roofline" in json.loads((out / "forward.json").read_text())
    assert [line.split()[2] for line in (out / "steps.log").read_text().splitlines()] == \
        list(steps)
    for name in ("tune_cold", "tune_warm"):
        assert (out / name / "gains.json").is_file()
        assert any(line.startswith("wall_ms ") for line in (out / f"{name}.log").open())
    assert not (out / "gradient.log").exists() and not (out / "lstm.log").exists()
    with tarfile.open(pack) as archive:
        names = set(archive.getnames())
    assert {f"suite/{name}.log" for name in steps} <= names
