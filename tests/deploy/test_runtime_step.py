"""``Runtime.step`` under any input (issue 12 §3): never an exception, never NaN, never a
command outside the bundle's limits; each refusal flagged; offset calibration refusals."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from jaxslide_runtime import bundle as rt_bundle
from jaxslide_runtime import sliding_ds as rt
from jaxslide_runtime.runtime import (ABSURD_FORCE, CALIBRATION_MAX_HORIZONTAL_OFFSET,
                                      MIN_CALIBRATION_SAMPLES, Runtime, RuntimeFault)

#: Slack on the limit checks [m/s, rad/s]: the limits are applied with min/max, exactly.
LIMIT_SLACK = 0.0

PAPER = rt_bundle.paper_bundle()
LIMITS = PAPER.params.limits
DT = PAPER.params.time_step


def _lstm_bundle():
    rng = np.random.default_rng(0)
    arrays = {k: rng.normal(0, 0.3, shape).astype(np.float32)
              for k, shape in rt_bundle.lstm_weight_shapes().items()}
    arrays["input_scale"] = np.full(6, 40.0, np.float32)
    arrays["output_scale"] = np.array([80.0, 80.0, 8.0], np.float32)
    manifest = rt_bundle.build_manifest(rt.ControllerParams(), "lstm", arrays, {})
    manifest["content_sha256"] = rt_bundle.content_hash(manifest, arrays)
    return rt_bundle.check_manifest(manifest, arrays)


LSTM = _lstm_bundle()

garbage_float = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1e300, -1e300,
                     1e-300, math.nan, math.inf, -math.inf, 40.0, 15.0, 45.0]),
    st.floats(-200, 200))
wrench = st.one_of(st.lists(garbage_float, min_size=6, max_size=6),
                   st.lists(garbage_float, min_size=0, max_size=9),
                   st.just(None), st.just("text"), st.just([[1.0] * 6]))
nominal = st.one_of(st.lists(garbage_float, min_size=2, max_size=2),
                    st.lists(st.floats(-2, 2), min_size=2, max_size=2),
                    st.lists(garbage_float, min_size=0, max_size=3), st.just(None))
times = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(None),
                  st.sampled_from(["0.1", [0.0]]))


def check_command(out, previous):
    assert math.isfinite(out.linear) and math.isfinite(out.angular)
    assert LIMITS.min_speed - LIMIT_SLACK <= out.linear <= LIMITS.max_speed + LIMIT_SLACK
    assert abs(out.angular) <= LIMITS.max_turn_rate + LIMIT_SLACK
    # Within the acceleration limits of the previous command (up to the float sum's rounding).
    assert abs(out.linear - previous[0]) <= LIMITS.max_acceleration * DT * (1 + 1e-12) + 1e-15
    assert abs(out.angular - previous[1]) <= LIMITS.max_angular_acceleration * DT * (1 + 1e-12) + 1e-15
    assert np.all(np.isfinite(out.estimate)) and math.isfinite(out.contact_force)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(wrench, nominal, times), min_size=1, max_size=25),
       st.sampled_from(["raw", "lstm"]), st.sampled_from(rt.CONTROLLERS))
def test_step_never_fails_on_garbage(steps, estimator, kind):
    import dataclasses

    bundle = PAPER if estimator == "raw" else LSTM
    bundle = dataclasses.replace(bundle, params=dataclasses.replace(bundle.params, kind=kind))
    runtime = Runtime(bundle)
    runtime.set_offset(np.zeros(6))
    for w, n, t in steps:
        previous = runtime.command
        out = runtime.step(w, n, t)
        check_command(out, previous)
        if out.faults:  # every refusal answers with the safe command
            np.testing.assert_array_equal([out.linear, out.angular],
                                          rt.safe_command(previous, LIMITS, DT))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.lists(st.floats(-300, 300), min_size=6, max_size=6),
                          st.lists(st.floats(-1.5, 1.5), min_size=2, max_size=2)),
                min_size=1, max_size=40),
       st.sampled_from(["raw", "lstm"]))
def test_healthy_inputs_run_the_law(steps, estimator):
    runtime = Runtime(PAPER if estimator == "raw" else LSTM)
    runtime.set_offset(np.zeros(6))
    for k, (w, n) in enumerate(steps):
        previous = runtime.command
        out = runtime.step(w, n, k * DT)
        assert out.faults == RuntimeFault.NONE
        check_command(out, previous)


def test_each_refusal_is_flagged_and_safe():
    runtime = Runtime(PAPER)
    runtime.set_offset(np.zeros(6))
    runtime.reset((1.0, 0.5))
    cases = [
        (([0.0] * 5, [1, 0], 1.0), RuntimeFault.BAD_SHAPE),
        ((None, [1, 0], 1.0), RuntimeFault.BAD_SHAPE),
        (([0.0] * 6, [1, 0, 0], 1.0), RuntimeFault.BAD_SHAPE),
        (([0.0] * 6, [1, 0], None), RuntimeFault.BAD_SHAPE),
        (([math.nan] + [0.0] * 5, [1, 0], 1.0), RuntimeFault.NONFINITE_INPUT),
        (([0.0] * 6, [math.inf, 0], 1.0), RuntimeFault.NONFINITE_INPUT),
        (([0.0] * 6, [1, 0], math.nan), RuntimeFault.NONFINITE_INPUT),
        (([2 * ABSURD_FORCE] + [0.0] * 5, [1, 0], 1.0), RuntimeFault.ABSURD_INPUT),
        (([0.0] * 6, [1e300, 0], 1.0), RuntimeFault.ABSURD_INPUT),
    ]
    for args, flag in cases:
        previous = runtime.command
        out = runtime.step(*args)
        assert out.faults == flag, (args, out)
        np.testing.assert_array_equal([out.linear, out.angular],
                                      rt.safe_command(previous, LIMITS, DT))
    assert runtime.step([0.0] * 6, [1, 0], 2.0).faults == RuntimeFault.NONE
    # Stale: the same time again, or earlier.
    assert runtime.step([0.0] * 6, [1, 0], 2.0).faults == RuntimeFault.STALE_INPUT
    assert runtime.step([0.0] * 6, [1, 0], 1.5).faults == RuntimeFault.STALE_INPUT
    assert runtime.step([0.0] * 6, [1, 0], 2.005).faults == RuntimeFault.NONE
    # Not calibrated.
    fresh = Runtime(PAPER)
    assert fresh.step([0.0] * 6, [1, 0], 0.0).faults == RuntimeFault.NOT_CALIBRATED


def test_safe_command_decelerates_to_zero():
    runtime = Runtime(PAPER)
    runtime.reset((1.5, 1.0))
    v = [runtime.command]
    for _ in range(200):
        out = runtime.stop_step()
        assert out.faults == RuntimeFault.NONE
        v.append(runtime.command)
    v = np.array(v)
    assert np.all(np.diff(np.abs(v[:, 0])) <= 0) and np.all(np.diff(np.abs(v[:, 1])) <= 0)
    steps_to_zero = int(np.argmax(v[:, 0] == 0.0))
    assert steps_to_zero == math.ceil(1.5 / (LIMITS.max_acceleration * DT))  # 150 periods
    assert np.all(v[-1] == 0.0)


def test_a_bad_sample_does_not_enter_the_lstm_window():
    a, b = Runtime(LSTM), Runtime(LSTM)
    for r in (a, b):
        r.set_offset(np.zeros(6))
    rng = np.random.default_rng(1)
    samples = rng.normal(0, 20, (20, 6))
    t = 0.0
    for k, s in enumerate(samples):
        t += DT
        out_a = a.step(s, [0.5, 0.0], t)
        if k == 10:
            assert b.step([math.nan] * 6, [0.5, 0.0], t).faults  # refused, window unchanged
        out_b = b.step(s, [0.5, 0.0], t + 1e-6 if k == 10 else t)
        np.testing.assert_allclose(out_a.estimate, out_b.estimate, rtol=0, atol=1e-12)


def _rest(rng, k=200, offset=(3.0, -2.0, 10.0, 0.3, -0.2, 0.1), noise=0.3):
    return np.asarray(offset) + rng.normal(0, noise, (k, 6)) * [1, 1, 1, 0.1, 0.1, 0.05]


def test_calibration_accepts_rest_and_refuses_touches():
    rng = np.random.default_rng(2)
    runtime = Runtime(PAPER)
    ok = runtime.calibrate(_rest(rng))
    assert ok.ok and np.allclose(runtime.offset, [3, -2, 10, 0.3, -0.2, 0.1], atol=0.1)
    offset = runtime.offset.copy()
    touched = _rest(rng)
    touched[100:150, 1] += np.linspace(0, 25, 50)  # a hand pressing in
    r = runtime.calibrate(touched)
    assert not r.ok and "touched" in r.reason
    np.testing.assert_array_equal(runtime.offset, offset)  # kept
    lean = _rest(rng)
    lean[:, 0] += np.linspace(0, 6, 200)  # slow lean: std 1.7 N, the halves 3 N apart
    r = runtime.calibrate(lean)
    assert not r.ok and "drifted" in r.reason
    pushed = _rest(rng, offset=(0.0, CALIBRATION_MAX_HORIZONTAL_OFFSET + 5, 0, 0, 0, 0))
    r = runtime.calibrate(pushed)
    assert not r.ok and "pushed" in r.reason
    assert not runtime.calibrate(_rest(rng, k=MIN_CALIBRATION_SAMPLES - 1)).ok
    nan = _rest(rng)
    nan[5, 2] = np.nan
    assert runtime.calibrate(nan).reason == "non-finite samples"
    assert not runtime.calibrate(np.zeros((200, 5))).ok


def test_fuzz_script_counts_nothing_bad_on_a_small_run(tmp_path):
    """benchmarks/fuzz_runtime.py at a small size: every must-be-zero count is 0 and its JSON
    says so (the 10⁶ run is the benchmark's)."""
    import json
    import sys
    from pathlib import Path

    bench = Path(__file__).resolve().parents[2] / "benchmarks"
    sys.path.insert(0, str(bench))
    try:
        import fuzz_runtime
    finally:
        sys.path.remove(str(bench))
    out = tmp_path / "fuzz.json"
    assert fuzz_runtime.main(["--samples", "3000", "--frames", "1000", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    s, f = report["runtime_step"], report["frames"]
    assert s["samples"] == 3000 and s["faulted_steps"] > 0  # the garbage was refused ...
    assert s["faulted_steps"] < s["samples"]  # ... and the healthy samples ran the law
    assert s["nan_commands"] == s["out_of_limit_commands"] == s["exceptions"] == 0
    assert f["corrupted_accepted"] == f["out_of_order_accepted"] == f["exceptions"] == 0
    assert f["frames_corrupted_sent"] >= 1000 and f["good_accepted"] > 0


def test_runtime_benchmark_small_run_writes_its_json(tmp_path):
    """benchmarks/bench_runtime.py at a small size (no HIL row): every row it could time has
    ordered percentiles, and the whole step was the Runtime's."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    out = tmp_path / "bench.json"
    done = subprocess.run([sys.executable, str(root / "benchmarks" / "bench_runtime.py"),
                           "--steps", "400", "--warmup", "50", "--rounds", "1",
                           "--coverage-steps", "100", "--hil-seconds", "0", "--json", str(out)],
                          capture_output=True, text=True, timeout=300, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(out.read_text())
    assert "Runtime" in report["runtime_measured"]
    timed = [r for r in report["results"] if not r.get("skipped")]
    assert {"lstm_stream", "controller_step", "runtime_step"} <= {r["name"] for r in timed}
    for r in timed:
        assert 0 < r["median_us"] <= r["p99_us"] <= r["p99_9_us"] <= r["max_us"], r
