"""The paper's ν-SVR contact estimator (SPEC §8): models, files, prediction and training.

One ν-SVR per output (F_x, F_y, M_z) maps one raw F/T sample (offset removed) without Fz,
``x = (F_x, F_y, M_x, M_y, M_z)``, to the applied wrench component (SPEC §8):

    ŷ(x) = Σ_j α_j · exp(−‖(s_j − (x − μ)/σ) / κ‖²) + b

with standardisation μ, σ, support vectors s_j (standardised units), dual coefficients α_j,
bias b and kernel scale κ (0.56 in the published models). The published models are
``reference/qolo_bumper_svr_{Fx,Fy,Tz}.npz``; :func:`load_svr` reads them.

Distance: with z = (x − μ)/(σ κ) and t_j = s_j/κ, ``‖t_j − z‖² = ‖z‖² + ‖t_j‖² − 2 z·t_j``,
one matmul per batch instead of a (batch, n, 5) difference tensor (~15× faster on CPU),
clamped at 0 against round-off. The matmuls run at ``Precision.HIGHEST``: on GPUs XLA's
default float32 dot may use TF32 (10-bit mantissa), far too coarse for ‖z‖² ~ 100. Batches
larger than ``chunk_size`` rows are mapped in chunks (:func:`jax.lax.map`), so memory stays
at chunk_size × n kernel values (n ≈ 30,000 for M_z). The expansion rounds the exponent to
~ε·(‖z‖² + ‖t_j‖²) instead of ~ε·‖t_j − z‖²: in float32 the prediction's error is ≤ ~5e-6 of
the sum's own scale Σ|α_j| k_j + |b| (≈ 3 mN on F_x near the calibration data, where the
α_j cancel from ~10⁴ to ~100 N) against ~1.2e-7 for direct differences; in float64 ~1e-14
(tests/test_svr.py compares with the direct formula).

Files (``.npz``, one per output; the published layout, float64):

================  =======  ===================================================
key               shape    meaning
================  =======  ===================================================
``mu``            (5,)     input mean μ [N, N, N·m, N·m, N·m]
``sigma``         (5,)     input standard deviation σ, same units, > 0
``sv``            (n, 5)   support vectors s_j, standardised (dimensionless)
``alpha``         (n,)     dual coefficients α_j [N or N·m]
``bias``          ()       bias b [N or N·m]
``kernel_scale``  ()       κ > 0 (dimensionless)
================  =======  ===================================================
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.pytree import pytree_dataclass
from jaxslide.validate import read_npz

#: Indices into a raw 6-channel sample (F_x, F_y, F_z, M_x, M_y, M_z) of the SVR inputs.
SVR_INPUTS = (0, 1, 3, 4, 5)
N_INPUTS = len(SVR_INPUTS)
OUTPUTS = ("fx", "fy", "mz")
#: File name suffix of each output's model (the published files call M_z "Tz").
FILE_SUFFIXES = {"fx": "Fx", "fy": "Fy", "mz": "Tz"}
KEYS = ("mu", "sigma", "sv", "alpha", "bias", "kernel_scale")
#: The published models' kernel scale κ.
KERNEL_SCALE = 0.56
#: Rows of a batch evaluated at once (memory chunk_size × n kernel values).
CHUNK_SIZE = 256
_HIGHEST = jax.lax.Precision.HIGHEST


@pytree_dataclass
class SVRModel:
    """One ν-SVR output (SPEC §8); every field is a leaf. Loaded models hold the file's
    float64 arrays; JAX computes at its default float width (float32 unless x64 is on).

    mu: (5,) input mean μ of (F_x, F_y, M_x, M_y, M_z) [N, N, N·m, N·m, N·m]
    sigma: (5,) input standard deviation σ, same units
    sv: (n, 5) support vectors s_j in standardised units (x − μ)/σ
    alpha: (n,) dual coefficients α_j [N or N·m]
    bias: () bias b [N or N·m]
    kernel_scale: () RBF kernel scale κ: k(a, b) = exp(−‖(a − b)/κ‖²)
    """

    mu: jnp.ndarray
    sigma: jnp.ndarray
    sv: jnp.ndarray
    alpha: jnp.ndarray
    bias: jnp.ndarray
    kernel_scale: jnp.ndarray


@pytree_dataclass
class SVREstimator:
    """The three ν-SVR models: F_x [N], F_y [N], M_z [N·m] from one raw sample."""

    fx: SVRModel
    fy: SVRModel
    mz: SVRModel


def _predict_rows(model: SVRModel, x):
    """(B, 5) → (B,), all rows at once."""
    scale = model.sigma * model.kernel_scale
    z = (x - model.mu) / scale                                  # (B, 5)
    t = model.sv / model.kernel_scale                           # (n, 5)
    cross = jnp.matmul(z, t.T, precision=_HIGHEST)              # (B, n)
    d2 = jnp.sum(z * z, -1)[:, None] + jnp.sum(t * t, -1)[None, :] - 2.0 * cross
    kernel = jnp.exp(-jnp.maximum(d2, 0.0))
    return jnp.matmul(kernel, model.alpha, precision=_HIGHEST) + model.bias


def svr_predict(model: SVRModel, x, chunk_size: int = CHUNK_SIZE) -> jnp.ndarray:
    """ŷ(x) of SPEC §8, x: (..., 5) (F_x, F_y, M_x, M_y, M_z) [N, N·m] → (...,).

    Jittable and vmappable (chunk_size is static: pass it with ``static_argnames``). Inside
    ``vmap`` the chunking applies per mapped call; for large batches give them as leading
    axes of x instead.
    """
    x = jnp.asarray(x)
    if x.shape[-1] != N_INPUTS:
        raise ValueError(f"x: expected shape (..., {N_INPUTS}) (F_x, F_y, M_x, M_y, M_z), "
                         f"got {x.shape}")
    dtype = jnp.result_type(x, model.alpha, float)
    # Leaves as JAX arrays of one dtype before lax.map closes over them: a closed-over NumPy
    # leaf is cached as a device constant of the float width current at the first call,
    # which a later call under ``jax.enable_x64`` would otherwise be handed.
    model = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), model)
    batch = x.shape[:-1]
    rows = x.reshape(-1, N_INPUTS).astype(dtype)
    if rows.shape[0] <= chunk_size:
        out = _predict_rows(model, rows)
    else:
        out = jax.lax.map(lambda r: _predict_rows(model, r[None])[0], rows,
                          batch_size=chunk_size)
    return out.reshape(batch)


def svr_inputs(raw) -> jnp.ndarray:
    """(..., 6) raw sample(s) (F_x, F_y, F_z, M_x, M_y, M_z) → (..., 5) without F_z."""
    raw = jnp.asarray(raw)
    if raw.shape[-1] != 6:
        raise ValueError(f"raw: expected shape (..., 6) (F_x, F_y, F_z, M_x, M_y, M_z), "
                         f"got {raw.shape}")
    return raw[..., jnp.array(SVR_INPUTS)]


def predict(estimator: SVREstimator, raw, chunk_size: int = CHUNK_SIZE) -> jnp.ndarray:
    """Estimated (F_x, F_y, M_z) [N, N, N·m], shape (..., 3), from raw (..., 6) samples."""
    x = svr_inputs(raw)
    return jnp.stack([svr_predict(getattr(estimator, k), x, chunk_size) for k in OUTPUTS], -1)


# ---------------------------------------------------------------------------------------
# Files


def _as_scalar(value, where, key):
    value = np.asarray(value)
    if value.size != 1:
        raise ValueError(f"{where}: {key} has shape {value.shape}, expected a scalar")
    return value.reshape(())


def validate_svr_model(arrays: dict, where: str = "SVR model") -> SVRModel:
    """Check the six arrays of one model (see the module docstring) and build the model
    (float64 NumPy leaves). Errors name ``where``, the key, its shape or value."""
    missing = [k for k in KEYS if k not in arrays]
    if missing:
        raise ValueError(f"{where}: missing key(s) {missing} (expected {list(KEYS)})")
    a = {}
    for key in KEYS:
        value = np.asarray(arrays[key])
        if not (np.issubdtype(value.dtype, np.floating) or np.issubdtype(value.dtype, np.integer)):
            raise ValueError(f"{where}: {key} has dtype {value.dtype}, expected numbers")
        a[key] = value.astype(np.float64)
    for key in ("bias", "kernel_scale"):
        a[key] = _as_scalar(a[key], where, key)
    for key in ("mu", "sigma"):
        if a[key].shape != (N_INPUTS,):
            raise ValueError(f"{where}: {key} has shape {a[key].shape}, expected ({N_INPUTS},)")
    if a["sv"].ndim != 2 or a["sv"].shape[1] != N_INPUTS or a["sv"].shape[0] == 0:
        raise ValueError(f"{where}: sv has shape {a['sv'].shape}, expected (n, {N_INPUTS}) "
                         "with n ≥ 1")
    n = a["sv"].shape[0]
    if a["alpha"].shape != (n,):
        raise ValueError(f"{where}: alpha has shape {a['alpha'].shape}, expected ({n},) "
                         "(one per support vector)")
    for key, value in a.items():
        if not np.all(np.isfinite(value)):
            raise ValueError(f"{where}: {key} holds non-finite values")
    if not np.all(a["sigma"] > 0):
        raise ValueError(f"{where}: sigma must be > 0, got {a['sigma']}")
    if not a["kernel_scale"] > 0:
        raise ValueError(f"{where}: kernel_scale must be > 0, got {a['kernel_scale']}")
    return SVRModel(**a)


def load_svr_model(path) -> SVRModel:
    """Read and validate one model file (``qolo_bumper_svr_Fx.npz`` …)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SVR model file {path} does not exist")
    arrays = read_npz(path, "an SVR model file (.npz)")
    return validate_svr_model(arrays, where=str(path))


def svr_paths(prefix_or_dir) -> dict[str, Path]:
    """Output → file: ``PREFIX_Fx.npz`` … for a prefix; for a directory, its ``svr_Fx.npz`` …
    or the one ``*_svr_Fx.npz`` … set in it."""
    p = Path(prefix_or_dir)
    if p.is_dir():
        if (p / f"svr_{FILE_SUFFIXES['fx']}.npz").is_file():
            prefix = p / "svr"
        else:
            found = sorted(p.glob(f"*_svr_{FILE_SUFFIXES['fx']}.npz"))
            if len(found) != 1:
                raise FileNotFoundError(
                    f"{p}: expected svr_Fx.npz or exactly one *_svr_Fx.npz, found "
                    f"{[f.name for f in found]}")
            prefix = p / found[0].name[:-len(f"_{FILE_SUFFIXES['fx']}.npz")]
    else:
        prefix = p
    return {k: prefix.parent / f"{prefix.name}_{s}.npz" for k, s in FILE_SUFFIXES.items()}


def load_svr(prefix_or_dir) -> SVREstimator:
    """The three models, e.g. ``load_svr("../shared/reference/qolo_bumper_svr")``."""
    paths = svr_paths(prefix_or_dir)
    missing = [str(p) for p in paths.values() if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"SVR model file(s) {missing} do not exist")
    return SVREstimator(**{k: load_svr_model(p) for k, p in paths.items()})


def save_svr_model(path, model: SVRModel) -> Path:
    """Write one model in the published layout (float64)."""
    path = Path(path)
    arrays = {k: np.asarray(getattr(model, k), np.float64) for k in KEYS}
    validate_svr_model(arrays, where=str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:  # an open file: np.savez would otherwise append ".npz"
        np.savez(f, **arrays)
    return path


def save_svr(prefix, estimator: SVREstimator) -> dict[str, Path]:
    """Write ``PREFIX_Fx.npz``, ``PREFIX_Fy.npz``, ``PREFIX_Tz.npz``."""
    prefix = Path(prefix)
    return {k: save_svr_model(prefix.parent / f"{prefix.name}_{s}.npz", getattr(estimator, k))
            for k, s in FILE_SUFFIXES.items()}


# ---------------------------------------------------------------------------------------
# Training (scikit-learn, host side)


def standardisation(inputs) -> tuple[np.ndarray, np.ndarray]:
    """(μ, σ) of (n, 5) training inputs; σ is the sample standard deviation (ddof 1, as
    MATLAB's ``fitrsvm(..., 'Standardize', true)``), 1 for a constant column."""
    inputs = np.asarray(inputs, np.float64)
    mu = inputs.mean(0)
    sigma = inputs.std(0, ddof=1) if len(inputs) > 1 else np.ones(inputs.shape[1])
    return mu, np.where(sigma > 0, sigma, 1.0)


def default_box_constraint(targets) -> float:
    """C = IQR(y)/1.349, MATLAB ``fitrsvm``'s default (a robust σ of y); 1 if IQR is 0. The
    published models' |α| reach 5.57 (F_x), 33.8 (F_y) and 0.304 (M_z): box constraints of
    that kind."""
    q75, q25 = np.percentile(np.asarray(targets, np.float64), [75, 25])
    return float((q75 - q25) / 1.349) if q75 > q25 else 1.0


def from_sklearn(fitted, mu, sigma, kernel_scale: float) -> SVRModel:
    """An :class:`SVRModel` from a fitted ``sklearn.svm.NuSVR`` (or ``SVR``) trained with
    ``kernel='rbf', gamma=1/kernel_scale**2`` on the standardised inputs (x − μ)/σ."""
    gamma = getattr(fitted, "_gamma", fitted.gamma)
    if fitted.kernel != "rbf" or not np.isclose(gamma, 1.0 / kernel_scale ** 2, rtol=1e-12):
        raise ValueError(f"from_sklearn: expected kernel='rbf', gamma={1 / kernel_scale ** 2}, "
                         f"got kernel={fitted.kernel!r}, gamma={gamma}")
    return validate_svr_model({
        "mu": mu, "sigma": sigma, "sv": fitted.support_vectors_,
        "alpha": np.asarray(fitted.dual_coef_).reshape(-1),
        "bias": np.asarray(fitted.intercept_).reshape(()), "kernel_scale": kernel_scale},
        where="from_sklearn")


def _subsample(n: int, max_samples, seed: int):
    if max_samples is None or n <= max_samples:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, int(max_samples), replace=False))


def fit_svr(inputs, targets, nu: float = 0.5, C: float | None = None,
            kernel_scale: float = KERNEL_SCALE, max_samples: int | None = 10_000,
            seed: int = 0, tol: float = 1e-3, cache_size: float = 500.0) -> SVRModel:
    """Train one ν-SVR (``sklearn.svm.NuSVR``, RBF, γ = 1/κ²) on (n, 5) inputs
    (F_x, F_y, M_x, M_y, M_z) [N, N·m] and (n,) targets.

    Inputs are standardised with the training set's μ, σ (:func:`standardisation`), so the
    model evaluates exactly by SPEC §8's formula. C None: :func:`default_box_constraint`.
    NuSVR's cost grows as O(n²) in time and kernel cache: more than ``max_samples`` rows are
    subsampled (seeded, without replacement); None uses them all.
    """
    from sklearn.svm import NuSVR

    inputs = np.asarray(inputs, np.float64)
    targets = np.asarray(targets, np.float64)
    if inputs.ndim != 2 or inputs.shape[1] != N_INPUTS:
        raise ValueError(f"fit_svr: inputs must have shape (n, {N_INPUTS}), got {inputs.shape}")
    if targets.shape != (inputs.shape[0],):
        raise ValueError(f"fit_svr: targets must have shape ({inputs.shape[0]},), got "
                         f"{targets.shape}")
    if not (np.all(np.isfinite(inputs)) and np.all(np.isfinite(targets))):
        raise ValueError("fit_svr: inputs and targets must be finite")
    if not 0 < nu <= 1:
        raise ValueError(f"fit_svr: nu = {nu} must be in (0, 1]")
    if not kernel_scale > 0:
        raise ValueError(f"fit_svr: kernel_scale = {kernel_scale} must be > 0")
    keep = _subsample(len(inputs), max_samples, seed)
    inputs, targets = inputs[keep], targets[keep]
    mu, sigma = standardisation(inputs)
    C = default_box_constraint(targets) if C is None else float(C)
    if not C > 0:
        raise ValueError(f"fit_svr: C = {C} must be > 0")
    fitted = NuSVR(nu=nu, C=C, kernel="rbf", gamma=1.0 / kernel_scale ** 2, tol=tol,
                   cache_size=cache_size).fit((inputs - mu) / sigma, targets)
    return from_sklearn(fitted, mu, sigma, kernel_scale)


def fit_svr_estimator(raw, applied, max_samples: int | None = 10_000, seed: int = 0,
                      **kw) -> SVREstimator:
    """Train the three models from raw (n, 6) samples and the applied (n, 3) wrench
    (F_x, F_y, M_z). One seeded subsample of ``max_samples`` rows serves all three;
    other keywords go to :func:`fit_svr`."""
    raw = np.asarray(raw, np.float64)
    applied = np.asarray(applied, np.float64)
    if raw.ndim != 2 or raw.shape[1] != 6:
        raise ValueError(f"fit_svr_estimator: raw must have shape (n, 6), got {raw.shape}")
    if applied.shape != (raw.shape[0], len(OUTPUTS)):
        raise ValueError(f"fit_svr_estimator: applied must have shape ({raw.shape[0]}, 3), "
                         f"got {applied.shape}")
    keep = _subsample(len(raw), max_samples, seed)
    x = raw[keep][:, list(SVR_INPUTS)]
    return SVREstimator(**{k: fit_svr(x, applied[keep, j], max_samples=None, **kw)
                           for j, k in enumerate(OUTPUTS)})
