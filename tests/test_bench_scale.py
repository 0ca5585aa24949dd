"""Smoke run of ``benchmarks/bench_scale.py`` (tiny N and horizon, 2 forced CPU devices): the
JSON's fields, the memory fit against its own points, and the sharded tuning step against the
one-device step."""

import json

import numpy as np
import pytest

from test_bench_smoke import run_benchmark

#: The 2-device step's objective and gradient against the one-device step's: float rounding
#: of a 10-control-period simulation (each device runs the one-device code on N / 2).
SHARDED_RTOL = 1e-4
#: The fit a + b N against its own two points (two points: exact but for rounding).
FIT_RTOL = 1e-9


@pytest.mark.slow
def test_bench_scale_smoke(tmp_path):
    out = tmp_path / "scale.json"
    proc = run_benchmark("bench_scale.py", "--count", 16, "--horizon", 0.05,
                         "--memory-batches", "8,16", "--workloads", "forward_mode_clipped",
                         "--repeats", 1, "--devices", 2, "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    report = json.loads(out.read_text())
    assert {"platform", "device_kind", "device_count"} <= set(report["device"])
    assert report["device"]["device_count"] == 2
    assert {"python", "jax", "jaxlib", "numpy"} <= set(report["versions"])
    assert report["config"]["control_steps"] == 10 and report["config"]["count"] == 16

    fit = report["memory"]["forward_mode_clipped"]
    assert "error" not in fit and fit["b_bytes_per_scenario"] > 0
    for p in fit["points"]:
        np.testing.assert_allclose(fit["a_bytes"] + fit["b_bytes_per_scenario"] * p["batch"],
                                   p["total"], rtol=FIT_RTOL)
        assert p["total"] == p["argument"] + p["output"] + p["temp"]
    assert report["memory"]["scenarios"]["bytes_per_scenario"] > 0

    one, two = report["step"], report["step_devices"]
    for step, devices in ((one, 1), (two, 2)):
        assert "error" not in step, step.get("error")
        assert step["devices"] == devices and step["finite"] is True
        assert step["step_s"] > 0 and step["compile_s"] > 0
        np.testing.assert_allclose(step["steps_per_s"], 16 * 10 / step["step_s"], rtol=1e-9)
        assert min(step["peak_memory_bytes"]) > 0
    # The step's count is a memory batch: its compiled bytes are that point's, predicted.
    assert one["compiled_in"].startswith("memory fit")
    np.testing.assert_allclose(one["predicted_bytes"], one["compiled_bytes"]["total"],
                               rtol=FIT_RTOL)
    np.testing.assert_allclose(two["objective"], one["objective"], rtol=SHARDED_RTOL)
    np.testing.assert_allclose(two["gradient"], one["gradient"], rtol=SHARDED_RTOL,
                               atol=SHARDED_RTOL * np.max(np.abs(one["gradient"])))
    assert np.any(np.asarray(one["gradient"]) != 0)
    c = report["comparison"]
    assert c["gradient_max_rel_diff"] <= SHARDED_RTOL and c["speedup"] > 0
    assert "devices vs 1" in proc.stdout


def test_bench_scale_refuses_bad_flags_before_any_work():
    for args, flag in ((("--memory-batches", "8"), "--memory-batches"),
                       (("--workloads", "forward,bogus"), "--workloads"),
                       (("--count", 0), "--count"),
                       (("--devices", 0), "--devices"),
                       (("--config", "/nonexistent.toml"), "--config")):
        bad = run_benchmark("bench_scale.py", *args, timeout=120)
        assert bad.returncode != 0 and flag in bad.stderr, (args, bad.stderr)
