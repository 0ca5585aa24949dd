"""ν-SVR estimator: the published models against a plain NumPy evaluation of SPEC §8's
formula, files, training against scikit-learn, gradients.

Tolerances are relative to the sum's own scale, ``Σ_j |α_j| k_j(x) + |b|``: the published
α_j (±5.57 over 13,886 support vectors for F_x) cancel to outputs of ~100 N from terms
whose magnitudes add to ~10⁴, so no evaluation order can beat ε·(that scale). The float32
direct formula reaches ~1.2e-7 (≈ ε) of it; the matmul expansion of ‖a − b‖² used by
:func:`svr.svr_predict` ~5e-6 (≈ 3 mN on F_x), the price of being ~15× faster.
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import reference_dir  # noqa: E402
from jaxslide.estimation import svr

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_svr")

FLOAT32_TOLERANCE = 2e-5
FLOAT64_TOLERANCE = 1e-12
#: svr_predict against sklearn's NuSVR.predict (both float64), relative to max(|y|, 1).
SKLEARN_TOLERANCE = 1e-10
PREFIX = "qolo_bumper_svr"


@pytest.fixture(scope="module")
def published():
    prefix = reference_dir() / PREFIX
    if not (reference_dir() / f"{PREFIX}_Fx.npz").is_file():
        pytest.skip(f"published SVR models {prefix}_*.npz not found (set JAXSLIDE_REFERENCE "
                    "to the reference folder)")
    return svr.load_svr(prefix)


def numpy_svr(model, x, chunk=100):
    """SPEC §8 in float64 with direct differences: (prediction, Σ|α|k + |b|)."""
    m = {k: np.asarray(getattr(model, k), np.float64) for k in svr.KEYS}
    pred, scale = [], []
    for rows in np.array_split(np.asarray(x, np.float64), max(1, len(x) // chunk)):
        d = (m["sv"][None] - ((rows - m["mu"]) / m["sigma"])[:, None]) / m["kernel_scale"]
        k = np.exp(-np.sum(d * d, -1))
        pred.append(k @ m["alpha"] + m["bias"])
        scale.append(k @ np.abs(m["alpha"]) + np.abs(m["bias"]))
    return np.concatenate(pred), np.concatenate(scale)


def make_inputs(published, seed=0):
    """(n, 6) raw samples: wide random, realistic bumper wrenches, and points near the
    support vectors (where the kernel sums are large: the calibration data's range)."""
    rng = np.random.default_rng(seed)
    m = published.fx
    wide = np.zeros((400, 6))
    wide[:, list(svr.SVR_INPUTS)] = m.mu + 3 * m.sigma * rng.normal(size=(400, 5))
    wide[:, 2] = 20 * rng.normal(size=400)
    realistic = np.zeros((300, 6))
    realistic[:, 0] = rng.uniform(-50, 300, 300)
    realistic[:, 1] = rng.uniform(-150, 150, 300)
    realistic[:, 2] = rng.uniform(-20, 20, 300)
    realistic[:, 3:5] = rng.uniform(-3, 3, (300, 2))
    realistic[:, 5] = rng.uniform(-30, 30, 300)
    sv = np.concatenate([getattr(published, k).sv for k in svr.OUTPUTS])
    near = np.zeros((500, 6))
    z = sv[rng.integers(0, len(sv), 500)] + 0.1 * rng.normal(size=(500, 5))
    near[:, list(svr.SVR_INPUTS)] = z * m.sigma + m.mu
    near[:, 2] = 20 * rng.normal(size=500)
    return np.concatenate([wide, realistic, near])


@pytest.fixture(scope="module")
def inputs(published):
    return make_inputs(published)




@pytest.fixture(scope="module")
def reference(published, inputs):
    x = inputs[:, list(svr.SVR_INPUTS)]
    out = [numpy_svr(getattr(published, k), x) for k in svr.OUTPUTS]
    return np.stack([o[0] for o in out], -1), np.stack([o[1] for o in out], -1)


def test_published_files(published):
    sizes = {k: getattr(published, k).sv.shape[0] for k in svr.OUTPUTS}
    assert sizes == {"fx": 13886, "fy": 1441, "mz": 29976}
    assert all(float(getattr(published, k).kernel_scale) == svr.KERNEL_SCALE
               for k in svr.OUTPUTS)


def test_float32_matches_numpy(published, inputs, reference):
    assert len(inputs) >= 1000
    pred, scale = reference
    ours = np.asarray(jax.jit(svr.predict)(published, inputs.astype(np.float32)))
    assert ours.dtype == np.float32 and ours.shape == (len(inputs), 3)
    assert np.all(np.abs(ours - pred) <= FLOAT32_TOLERANCE * scale), \
        np.max(np.abs(ours - pred) / scale, 0)


def test_float64_matches_numpy(published, inputs, reference):
    pred, scale = reference
    with jax.enable_x64(True):
        ours = np.asarray(jax.jit(svr.predict)(published, inputs))
    assert ours.dtype == np.float64
    assert np.all(np.abs(ours - pred) <= FLOAT64_TOLERANCE * scale), \
        np.max(np.abs(ours - pred) / scale, 0)


def test_chunking_vmap_and_single_sample(published, inputs):
    x = jnp.asarray(inputs[:600], jnp.float32)
    predict = jax.jit(svr.predict, static_argnames="chunk_size")
    chunked = np.asarray(predict(published, x))  # 600 rows > CHUNK_SIZE: lax.map in chunks
    whole = np.asarray(predict(published, x, chunk_size=1000))
    np.testing.assert_allclose(chunked, whole, rtol=1e-6, atol=1e-4)
    mapped = np.asarray(jax.jit(jax.vmap(svr.predict, (None, 0)))(published, x[:50]))
    np.testing.assert_allclose(mapped, chunked[:50], rtol=1e-6, atol=1e-4)
    one = predict(published, x[0])
    assert one.shape == (3,)
    np.testing.assert_allclose(one, chunked[0], rtol=1e-6, atol=1e-4)
    with pytest.raises(ValueError, match=r"expected shape \(\.\.\., 6\)"):
        svr.predict(published, x[:, :5])


def test_gradient_finite_and_matches_differences(published, inputs):
    grad = jax.jit(jax.vmap(jax.jacobian(svr.predict, 1), (None, 0)))
    g = np.asarray(grad(published, jnp.asarray(inputs[::20], jnp.float32)))
    assert g.shape == (len(inputs[::20]), 3, 6) and np.all(np.isfinite(g))
    np.testing.assert_array_equal(g[..., 2], 0.0)  # F_z is not an input
    with jax.enable_x64(True):
        raw = inputs[-3]  # near a support vector: a non-trivial gradient
        jac = np.asarray(jax.jit(jax.jacobian(svr.predict, 1))(published, jnp.asarray(raw)))
        h = 1e-5 * np.maximum(np.abs(raw), 1.0)
        steps = np.concatenate([raw + np.diag(h), raw - np.diag(h)])  # (12, 6)
        values = np.asarray(jax.jit(svr.predict)(published, jnp.asarray(steps)))
    fd = ((values[:6] - values[6:]) / (2 * h[:, None])).T  # (3, 6)
    assert np.max(np.abs(jac)) > 1e-3
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-7)


def test_round_trip(published, tmp_path, inputs):
    paths = svr.save_svr(tmp_path / "copy_svr", published)
    assert sorted(p.name for p in paths.values()) == [
        "copy_svr_Fx.npz", "copy_svr_Fy.npz", "copy_svr_Tz.npz"]
    for source in (tmp_path / "copy_svr", tmp_path):  # a prefix, a folder of *_svr_*.npz
        loaded = svr.load_svr(source)
        for k in svr.OUTPUTS:
            for key in svr.KEYS:
                np.testing.assert_array_equal(getattr(getattr(loaded, k), key),
                                              getattr(getattr(published, k), key))
    plain = tmp_path / "plain"
    svr.save_svr(plain / "svr", published)  # a folder of svr_Fx.npz …
    np.testing.assert_array_equal(np.asarray(svr.predict(svr.load_svr(plain), inputs[:20])),
                                  np.asarray(svr.predict(published, inputs[:20])))


def _good_arrays():
    rng = np.random.default_rng(0)
    return {"mu": np.zeros(5), "sigma": np.ones(5), "sv": rng.normal(size=(7, 5)),
            "alpha": rng.normal(size=7), "bias": np.array(0.5), "kernel_scale": np.array(0.56)}


@pytest.mark.parametrize("change, message", [
    (lambda a: a.pop("alpha"), r"missing key\(s\) \['alpha'\]"),
    (lambda a: a.update(alpha=np.ones(6)), r"alpha has shape \(6,\), expected \(7,\)"),
    (lambda a: a.update(sv=np.ones((7, 6))), r"sv has shape \(7, 6\), expected \(n, 5\)"),
    (lambda a: a.update(mu=np.ones(6)), r"mu has shape \(6,\), expected \(5,\)"),
    (lambda a: a.update(sigma=np.array([1, 1, 0, 1, 1.0])), "sigma must be > 0"),
    (lambda a: a.update(kernel_scale=np.array(0.0)), "kernel_scale must be > 0"),
    (lambda a: a.update(bias=np.ones(2)), r"bias has shape \(2,\), expected a scalar"),
    (lambda a: a["sv"].__setitem__((0, 0), np.nan), "sv holds non-finite values"),
])
def test_load_errors(tmp_path, change, message):
    arrays = _good_arrays()
    change(arrays)
    path = tmp_path / "bad_Fx.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match=f"bad_Fx.npz: {message}"):
        svr.load_svr_model(path)


def test_load_missing_and_garbage(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing_Tz.npz"):
        svr.load_svr(tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match="svr_Fx.npz"):
        svr.load_svr(tmp_path)  # an empty folder
    path = tmp_path / "garbage_Fx.npz"
    path.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="garbage_Fx.npz: not an SVR model file"):
        svr.load_svr_model(path)


def synthetic(rng, n):
    """A bumper-like calibration set: applied (F_x, F_y, M_z) from a push of random
    force and lever arm, raw (n, 6) readings a mildly nonlinear, noisy map of it (the raw
    samples lie near a 3-D manifold, as real calibration data do)."""
    fx = rng.uniform(-20, 200, n)
    fy = rng.uniform(-100, 100, n)
    arm = rng.uniform(-0.2, 0.2, n)
    mz = arm * fx + 0.05 * fy
    raw = np.stack([-0.9 * fx - 0.1 * fy + 0.001 * fx ** 2,
                    0.95 * fy + 0.3 * np.abs(fx) ** 1.2 * np.sign(fy),
                    10 * rng.normal(size=n), 0.004 * fy, -0.006 * fx + 0.5 * arm,
                    0.9 * mz + 0.01 * fy], -1)
    raw += rng.normal(size=raw.shape) * np.array([1, 1, 0, 0.01, 0.01, 0.05])
    return raw, np.stack([fx, fy, mz], -1)


#: Small training sets cover the calibration manifold too thinly for the published κ = 0.56:
#: the fit tests use a wider kernel (fit_svr's κ is a parameter like any other).
FIT_KERNEL_SCALE = 1.0


def test_fit_svr_reproduces_sklearn():
    from sklearn.svm import NuSVR

    rng = np.random.default_rng(0)
    raw, applied = synthetic(rng, 900)
    x, y = raw[:, list(svr.SVR_INPUTS)], applied[:, 0]
    train, test = slice(0, 600), slice(600, None)
    model = svr.fit_svr(x[train], y[train], nu=0.5, kernel_scale=FIT_KERNEL_SCALE)
    mu, sigma = svr.standardisation(x[train])
    fitted = NuSVR(nu=0.5, C=svr.default_box_constraint(y[train]), kernel="rbf",
                   gamma=1 / FIT_KERNEL_SCALE ** 2).fit((x[train] - mu) / sigma, y[train])
    expected = fitted.predict((x[test] - mu) / sigma)
    with jax.enable_x64(True):
        ours = np.asarray(jax.jit(svr.svr_predict)(model, x[test]))
    assert np.max(np.abs(ours - expected) / np.maximum(np.abs(expected), 1)) <= SKLEARN_TOLERANCE
    np.testing.assert_array_equal(model.alpha, fitted.dual_coef_[0])
    # A sensible fit: held-out RMS error well below the target's spread.
    assert np.sqrt(np.mean((ours - y[test]) ** 2)) < 0.1 * np.std(y[test])
    # float32 (the default) within the float32 tolerance of the same sum's scale.
    ours32 = np.asarray(jax.jit(svr.svr_predict)(model, x[test].astype(np.float32)))
    _, scale = numpy_svr(model, x[test])
    assert np.all(np.abs(ours32 - expected) <= FLOAT32_TOLERANCE * scale)


def test_fit_svr_estimator_subsamples():
    rng = np.random.default_rng(1)
    raw, applied = synthetic(rng, 1500)
    kw = dict(max_samples=600, seed=3, kernel_scale=FIT_KERNEL_SCALE)
    est = svr.fit_svr_estimator(raw[:1200], applied[:1200], **kw)
    again = svr.fit_svr_estimator(raw[:1200], applied[:1200], **kw)
    np.testing.assert_array_equal(est.mz.sv, again.mz.sv)  # the subsample is seeded
    assert est.fx.sv.shape[0] <= 600
    np.testing.assert_array_equal(est.fx.mu, est.fy.mu)  # one subsample for the three
    pred = np.asarray(jax.jit(svr.predict)(est, raw[1200:].astype(np.float32)))
    rms = np.sqrt(np.mean((pred - applied[1200:]) ** 2, 0))
    assert np.all(rms < np.array([0.1, 0.1, 0.25]) * np.std(applied[1200:], 0)), rms
    with pytest.raises(ValueError, match=r"applied must have shape \(1200, 3\)"):
        svr.fit_svr_estimator(raw[:1200], applied[:1200, :2])
