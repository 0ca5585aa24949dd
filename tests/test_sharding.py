"""The scenario batch split over devices (jaxslide/sharding.py, simulate's shard_map).

On D devices, in a subprocess (this file run as a script) — the metrics, trajectories and
gradients of ``simulate`` on a sharded batch equal those of one device up to float32
rounding, with each device's part of the batch in its own CPU sub-batches on the CPU; the
results stay split over the devices, with no collective in the compiled forward pass; a
batch size that is not a multiple of D gives exactly N results. On one device (the rest of
the suite) the helpers return their input and simulate has no shard_map.
``global_scenarios`` is only tested in a single process.

The devices are those of the platform the caller's ``JAX_PLATFORMS`` names: unset or "cpu",
the CPU backend split in D = 2 by ``XLA_FLAGS`` (which must be set before JAX starts, hence
the subprocess); another platform (``JAX_PLATFORMS=cuda pytest -m slow
tests/test_sharding.py`` on a machine with several GPUs), all of its devices, the checks
skipped where it has only one.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxslide.simulate as sim
from jaxslide import sharding
from jaxslide.control.sliding_ds import ControllerParams
from jaxslide.metrics import METRIC_NAMES
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
from jaxslide.simulate import SimConfig, SimParams, simulate

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_sharding")

#: Sharded against one device, per metric and trajectory value: the batch size of each
#: device's code differs, and XLA:CPU's float32 rounding depends on it (vector and
#: remainder loops), amplified by the contact dynamics over 200 steps.
SHARDED_RTOL, SHARDED_ATOL = 1e-4, 1e-4
#: The same for the gradient of the tuning loss with respect to the sliding gains.
GRAD_RTOL, GRAD_ATOL = 1e-4, 1e-6

#: Devices of the forced CPU split.
CPU_DEVICES = 2
#: Scenarios per device of the sharded batch.
PER_DEVICE = 6
HORIZON = 1.0
ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------------
# One device (in process)


def test_one_device_is_a_no_op():
    if jax.device_count() != 1:
        pytest.skip("the suite runs on one device")
    sc = generate_scenarios(ScenarioConfig(count=3, seed=0))
    mesh = sharding.batch_mesh()
    assert mesh.axis_names == (sharding.BATCH_AXIS,) and mesh.size == 1
    assert sharding.shard_scenarios(sc) is sc
    assert sharding.global_scenarios(sc) is sc
    params = SimParams()
    assert sharding.replicate(params) is params
    jaxpr = str(jax.make_jaxpr(simulate, static_argnums=2)(params, sc, SimConfig(horizon=0.05)))
    assert "shard_map" not in jaxpr


def test_context_mesh_is_used():
    mesh = sharding.batch_mesh(jax.devices()[:1])
    assert sharding.simulation_mesh().size == jax.device_count()
    with jax.set_mesh(mesh):
        assert sharding.simulation_mesh() == mesh


# ---------------------------------------------------------------------------------------
# Two devices (subprocess)


def _worker() -> dict:
    """The D-device checks, run with the caller's platform (see :func:`sharded`)."""
    d = jax.device_count()
    out: dict = {"devices": d, "platform": jax.default_backend()}
    if d < 2:
        return out
    # On the CPU each device's 6 scenarios go in two sub-batches of 4 (with padding), as a
    # larger batch would; one device does the 6 D in more.
    sim.CPU_MAX_REDUCE_ELEMENTS = 2 * 4 + 1
    single = sharding.batch_mesh(jax.devices()[:1])
    sc = generate_scenarios(ScenarioConfig(count=PER_DEVICE * d, seed=5, approach_time=0.3))
    params = SimParams(controller=ControllerParams(mode="smooth"))

    def max_error(a, b):
        """Largest |a - b| beyond the tolerance (≤ 0 where within), over all leaves."""
        worst = -np.inf
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            x, y = np.asarray(x, float), np.asarray(y, float)
            assert x.shape == y.shape, (x.shape, y.shape)
            worst = max(worst, float(np.max(np.abs(x - y) - SHARDED_RTOL * np.abs(y))))
        return worst

    # Forward with trajectories: sharded inputs, results sharded, no collectives.
    cfg = SimConfig(horizon=HORIZON, record=True)
    ss = sharding.shard_scenarios(sc)
    out["input_spec"] = str(ss.nominal_speed.sharding.spec)
    compiled = simulate.lower(params, ss, cfg).compile()
    hlo = compiled.as_text()
    out["collectives"] = sum(hlo.count(op) for op in ("all-gather", "all-to-all",
                                                      "collective-permute", "all-reduce",
                                                      "reduce-scatter"))
    split = compiled(params, ss)
    with jax.set_mesh(single):
        plain = simulate(params, sc, cfg)
    leaves = jax.tree_util.tree_leaves(split)
    out["output_specs"] = sorted({str(x.sharding.spec) for x in leaves})
    out["output_devices"] = sorted({len(x.sharding.device_set) for x in leaves})
    out["shard_sizes"] = sorted({s.data.shape[0] for x in leaves for s in x.addressable_shards})
    out["forward_excess"] = max_error(split, plain)
    out["plain_devices"] = sorted({len(x.sharding.device_set)
                                   for x in jax.tree_util.tree_leaves(plain)})
    out["contacted"] = int(np.sum(np.asarray(plain.metrics.contacted) > 0))

    # N = 6 D - 1: not a multiple of D; exactly N results, those of the first N scenarios.
    n_odd = PER_DEVICE * d - 1
    out["n_odd"] = n_odd
    odd = sharding.shard_scenarios(sc.take(slice(0, n_odd)))
    out["odd_input_spec"] = str(odd.nominal_speed.sharding.spec)
    odd_result = simulate(params, odd, SimConfig(horizon=HORIZON))
    out["odd_shape"] = list(odd_result.metrics.peak_force.shape)
    out["odd_excess"] = max_error(odd_result.metrics, plain.metrics.__class__(
        **{k: getattr(plain.metrics, k)[:n_odd] for k in METRIC_NAMES}))

    # Gradient of a tuning loss w.r.t. the sliding gains, rematerialised periods.
    grad_cfg = SimConfig(horizon=HORIZON, remat=True)

    def loss(gains, scenarios):
        p = params.replace(controller=params.controller.replace(sliding=gains))
        m = simulate(p, scenarios, grad_cfg).metrics
        return jnp.mean(m.peak_force) / 100 + jnp.mean((m.mean_force - gains.force_limit) ** 2)

    grad = jax.jit(jax.grad(loss))
    g_split = grad(params.controller.sliding, ss)
    with jax.set_mesh(single):
        g_plain = jax.jit(jax.grad(loss))(params.controller.sliding, sc)
    out["grad_split"] = [float(x) for x in jax.tree_util.tree_leaves(g_split)]
    out["grad_plain"] = [float(x) for x in jax.tree_util.tree_leaves(g_plain)]

    # The tuner's gradient: forward-mode per-scenario Jacobian, quantile clip over the batch.
    from jaxslide.config import tune_config_from_dict
    from jaxslide.tune import gains as gain_map
    from jaxslide.tune.gradient import clipped_gradient
    from jaxslide.tune.objective import eval_sim, training_params
    config = tune_config_from_dict({"simulation": {"horizon": HORIZON}})
    clipped = jax.jit(clipped_gradient(config, training_params(config), eval_sim(config)))
    z = jnp.asarray(gain_map.to_unconstrained(params.controller.sliding, config.settings.gains))
    v_split, c_split = clipped(z, ss)
    with jax.set_mesh(single):
        v_plain, c_plain = clipped(z, sc)
    out["clipped_split"] = [float(v_split)] + [float(x) for x in c_split]
    out["clipped_plain"] = [float(v_plain)] + [float(x) for x in c_plain]

    # global_scenarios in one process: the same global batch as shard_scenarios.
    glob = sharding.global_scenarios(sc)
    out["global_same"] = all(
        a.sharding == b.sharding and np.array_equal(a, b)
        for a, b in zip(jax.tree_util.tree_leaves(glob), jax.tree_util.tree_leaves(ss)))
    try:
        sharding.global_scenarios(sc.take(slice(0, n_odd)))
        out["global_odd_error"] = None
    except ValueError as e:
        out["global_odd_error"] = str(e)
    return out


def worker_env(environ) -> dict:
    """The worker's environment for a caller's ``environ``: its platform (module doc); on
    the CPU, the forced split into CPU_DEVICES."""
    env = dict(environ)
    platform = environ.get("JAX_PLATFORMS", "").strip()
    if platform in ("", "cpu"):
        flags = f"{environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count="
        env.update(XLA_FLAGS=(flags + str(CPU_DEVICES)).strip(), JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(ROOT / "tests"),
                                         environ.get("PYTHONPATH", "")])
    return env


def test_worker_takes_the_callers_platform():
    cpu = worker_env({"XLA_FLAGS": "--xla_dump_to=/tmp/x"})
    assert cpu["JAX_PLATFORMS"] == "cpu"
    assert cpu["XLA_FLAGS"] == "--xla_dump_to=/tmp/x --xla_force_host_platform_device_count=2"
    gpu = worker_env({"JAX_PLATFORMS": "cuda"})
    assert gpu["JAX_PLATFORMS"] == "cuda" and "XLA_FLAGS" not in gpu


@pytest.fixture(scope="module")
def sharded() -> dict:
    proc = subprocess.run([sys.executable, __file__], env=worker_env(os.environ),
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if out["devices"] < 2:
        pytest.skip(f"the {out['platform']} platform has {out['devices']} device: the "
                    f"sharded checks need at least 2")
    return out


@pytest.mark.slow
def test_forward_sharded_equals_one_device(sharded):
    r = sharded
    if r["platform"] == "cpu":
        assert r["devices"] == CPU_DEVICES
    assert r["plain_devices"] == [1]  # the reference really ran on one device
    # the comparison covers contact, not only free driving
    assert r["contacted"] >= PER_DEVICE * r["devices"] // 2
    assert r["forward_excess"] <= SHARDED_ATOL


@pytest.mark.slow
def test_results_stay_sharded(sharded):
    r = sharded
    assert r["input_spec"] == "P('scenarios',)"
    assert r["output_specs"] == ["P('scenarios',)"]
    assert r["output_devices"] == [r["devices"]]
    assert r["shard_sizes"] == [PER_DEVICE]
    assert r["collectives"] == 0


@pytest.mark.slow
def test_batch_not_a_multiple_of_the_devices(sharded):
    r = sharded
    assert r["odd_input_spec"] == "P()"  # replicated, split by simulate
    assert r["odd_shape"] == [r["n_odd"]]
    assert r["odd_excess"] <= SHARDED_ATOL


@pytest.mark.slow
def test_gradient_sharded_equals_one_device(sharded):
    split, plain = np.asarray(sharded["grad_split"]), np.asarray(sharded["grad_plain"])
    assert np.all(np.isfinite(split)) and np.any(plain != 0)
    np.testing.assert_allclose(split, plain, rtol=GRAD_RTOL, atol=GRAD_ATOL)


@pytest.mark.slow
def test_tuner_gradient_sharded_equals_one_device(sharded):
    split, plain = (np.asarray(sharded[k]) for k in ("clipped_split", "clipped_plain"))
    assert np.all(np.isfinite(split)) and np.any(plain[1:] != 0)
    np.testing.assert_allclose(split, plain, rtol=GRAD_RTOL, atol=GRAD_ATOL)


@pytest.mark.slow
def test_global_scenarios_single_process(sharded):
    assert sharded["global_same"]
    assert f"multiple of {sharded['devices']}" in sharded["global_odd_error"]


if __name__ == "__main__":
    print(json.dumps(_worker()))
