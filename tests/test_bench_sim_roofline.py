"""``bench_sim.py --roofline`` and ``benchmarks/roofline.py``: the loop expansion of XLA's cost
analysis against a loop-free reference, and a smoke run whose cost per scenario-step must not
depend on the horizon."""

import json
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from test_bench_smoke import run_benchmark

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import roofline  # noqa: E402

#: Expanded loop cost against the unrolled program: the loops' counters (an add and a
#: compare per trip) are the only difference, 2 flops per trip against 3 × 1024 per trip.
UNROLLED_RTOL = 2e-3
#: The control loop's cost per scenario-step at 1 s against 2 s: the same loop body (the
#: set-up's share differs and is not compared).
HORIZON_RTOL = 1e-6
#: Fields of one report recomputed from its other fields (float rounding of the JSON).
FIELD_RTOL = 1e-9


def _nested(x, outer=3, inner=4, unrolled=False):
    def body(c):
        return jnp.sin(c) * 1.5 + c

    if unrolled:
        for _ in range(outer * inner):
            x = body(x)
        return x

    def outer_body(i, c):
        return jax.lax.fori_loop(0, inner, lambda j, d: body(d), c * 1.0001)

    return jax.lax.fori_loop(0, outer, outer_body, x)


def test_expanded_cost_of_nested_loops_equals_the_unrolled_program():
    x = jnp.linspace(0.0, 1.0, 1024, dtype=jnp.float32)
    looped = jax.jit(_nested).lower(x).compile()
    unrolled = jax.jit(lambda x: _nested(x, unrolled=True)).lower(x).compile()
    cost = roofline.ExpandedCost(looped.as_text(), control_trips=4)
    expanded = cost.expanded(cost.module.entry)
    reference = unrolled.cost_analysis()
    # The outer loop's own multiply (1024 flops per trip) is in the looped program only.
    np.testing.assert_allclose(expanded["flops"], reference["flops"] + 3 * 1024,
                               rtol=UNROLLED_RTOL)
    np.testing.assert_allclose(expanded["transcendentals"], reference["transcendentals"],
                               rtol=UNROLLED_RTOL)
    # The loops of 4 trips (inner), each run 3 times per call (outer).
    assert [runs for _, _, runs in cost.control_loops()] == [3]


def _check_point(r, batch, steps, seconds, devices=1):
    for key in ("per_step", "loop_per_step"):
        for name in ("flops", "bytes accessed"):
            assert math.isfinite(r[key][name]) and r[key][name] > 0, (key, name, r[key])
        assert r["loop_per_step"][name] <= r["per_step"][name]
    assert r["kernels_per_period"] > 0
    np.testing.assert_allclose(sum(r["kernels_by_opcode"].values()), r["kernels_per_period"],
                               rtol=FIELD_RTOL)
    np.testing.assert_allclose(r["steps_per_s"], batch * steps / seconds, rtol=FIELD_RTOL)
    np.testing.assert_allclose(r["seconds_per_kernel"],
                               seconds / steps / r["kernels_per_period"], rtol=FIELD_RTOL)
    # per_step is one device's program's; the bound is the devices' together.
    bandwidth = devices * PEAK_BANDWIDTH / r["per_step"]["bytes accessed"]
    flops = devices * PEAK_FLOPS / r["per_step"]["flops"]
    np.testing.assert_allclose(r["bound_steps_per_s"], min(bandwidth, flops), rtol=FIELD_RTOL)
    assert r["bound_by"] == ("bandwidth" if bandwidth < flops else "flops")
    np.testing.assert_allclose(r["fraction_of_bound"], r["steps_per_s"] / r["bound_steps_per_s"],
                               rtol=FIELD_RTOL)


PEAK_BANDWIDTH, PEAK_FLOPS = 2e10, 1e11


@pytest.mark.slow
def test_roofline_smoke_and_the_cost_per_step_does_not_depend_on_the_horizon(tmp_path):
    out = tmp_path / "roofline.json"
    proc = run_benchmark("bench_sim.py", "--roofline", "--batches", 4, "--horizon", 1.28, "--devices", 1,
                         "--repeats", 1, "--baseline-count", 1, "--peak-bandwidth",
                         PEAK_BANDWIDTH, "--peak-flops", PEAK_FLOPS, "--json", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "roofline" in proc.stdout and "us/kernel" in proc.stdout
    report = json.loads(out.read_text())
    assert report["roofline"]["peaks"]["bandwidth_bytes_per_s"] == PEAK_BANDWIDTH
    (row,) = report["results"]
    steps = report["config"]["control_steps"]
    assert steps == 256  # 8 chunks of the sensor noise's 32 periods (simulate.NOISE_CHUNK)
    devices = report["config"]["mesh_devices"]
    _check_point(row["forward_roofline"], 4, steps, row["forward_s"], devices)
    _check_point(row["grad_roofline"], 4, steps, row["grad_s"], devices)
    # One loop over the chunks of the horizon (the simulation's "horizon" scope); the gradient
    # has the forward and the backward pass.
    assert row["forward_roofline"]["control_loops"] == 1
    assert row["grad_roofline"]["control_loops"] == 2

    # The same workloads at twice the horizon, in process: the control loop's cost per step is the same.
    from bench_sim import make_workloads
    from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
    from jaxslide.simulate import SimConfig

    config, grad_config = SimConfig(horizon=2.56), SimConfig(horizon=2.56, remat=True)
    fwd_params, grad_params, forward, gradient, _ = make_workloads(config, grad_config,
                                                                   "exact")
    scen = generate_scenarios(ScenarioConfig(count=4, seed=0))
    peaks = {"bandwidth_bytes_per_s": PEAK_BANDWIDTH, "flops_per_s": PEAK_FLOPS}
    for work, compiled in (
            ("forward", jax.jit(forward).lower(fwd_params, scen).compile()),
            ("grad", jax.jit(gradient).lower(grad_params.controller.sliding, grad_params,
                                             scen).compile())):
        two = roofline.roofline(compiled, 4, 512, 1.0, peaks)
        one = row[f"{work}_roofline"]
        for name in ("flops", "transcendentals", "bytes accessed"):
            np.testing.assert_allclose(two["loop_per_step"][name], one["loop_per_step"][name],
                                       rtol=HORIZON_RTOL, err_msg=f"{work} {name}")
        np.testing.assert_allclose(two["kernels_per_period"], one["kernels_per_period"],
                                   rtol=HORIZON_RTOL)
        # XLA's own whole-call number counts the loop bodies once: far below the expansion.
        assert two["xla_whole"]["flops"] < 0.5 * two["per_step"]["flops"] * 4 * 512


def test_device_peaks_by_kind_and_flags(monkeypatch):
    class Device:
        def __init__(self, kind):
            self.device_kind = kind

    for kind, expected in (("NVIDIA H100 80GB HBM3", (3.35e12, 6.7e13)),
                           ("NVIDIA H100 PCIe", (2.0e12, 5.1e13)),
                           ("NVIDIA H200", (4.8e12, 6.7e13)), ("cpu", (None, None))):
        monkeypatch.setattr(jax, "devices", lambda kind=kind: [Device(kind)])
        p = roofline.device_peaks()
        assert (p["bandwidth_bytes_per_s"], p["flops_per_s"]) == expected, kind
    p = roofline.device_peaks(bandwidth=1e11, flops=2e12)
    assert (p["bandwidth_bytes_per_s"], p["flops_per_s"]) == (1e11, 2e12)


def test_roofline_flags_are_checked_before_any_work():
    bad = run_benchmark("bench_sim.py", "--peak-flops", 1e12, timeout=120)
    assert bad.returncode != 0 and "--peak-flops" in bad.stderr and "--roofline" in bad.stderr
    bad = run_benchmark("bench_sim.py", "--roofline", "--peak-bandwidth", -1, timeout=120)
    assert bad.returncode != 0 and "--peak-bandwidth" in bad.stderr
