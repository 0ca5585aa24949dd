"""Hard switches and their smooth surrogates, selected by a static mode.

Every switch in the sliding DS (activation, release, speed bound, command limits) goes
through these helpers. In ``"exact"`` mode they are the hard functions of SPEC §4; in
``"smooth"`` mode each is replaced by a surrogate of width ``temperature × scale`` that
converges to the hard function as the temperature goes to zero:

    step(x)    → σ(x / w)                       (logistic)
    relu(x)    → w · softplus(x / w)
    max(a, b)  → b + relu(a - b)
    clip(x)    → lo + relu(x - lo) - relu(x - hi)

The surrogates keep a non-zero gradient across the switch, so a loss downstream of an
activation threshold or a saturation still tells the tuner which way to move the gain.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

EXACT = "exact"
SMOOTH = "smooth"
MODES = (EXACT, SMOOTH)


def check_mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    return mode


def step(x, width, mode: str):
    """Heaviside step H(x > 0) or its logistic surrogate σ(x / width)."""
    if mode == EXACT:
        return (x > 0).astype(jnp.result_type(x, float))
    return jax.nn.sigmoid(x / width)


def relu(x, width, mode: str):
    """max(x, 0) or width · softplus(x / width)."""
    if mode == EXACT:
        return jnp.maximum(x, 0.0)
    return width * jax.nn.softplus(x / width)


def maximum(a, b, width, mode: str):
    """max(a, b) or its softplus surrogate (always ≥ max(a, b))."""
    return b + relu(a - b, width, mode)


def clip(x, lo, hi, width, mode: str):
    """clip(x, lo, hi) or a monotone surrogate that never leaves [lo, hi]."""
    if mode == EXACT:
        return jnp.clip(x, lo, hi)
    # Difference of two softplus ramps: monotone, and bounded in (lo, hi) for any x, so a
    # smooth controller still respects the robot's limits.
    return lo + relu(x - lo, width, mode) - relu(x - hi, width, mode)


def safe_norm(v, eps: float = 1e-12):
    """Euclidean norm over the last axis with a finite gradient at zero (gradient 0 there)."""
    sq = jnp.sum(v * v, axis=-1)
    nonzero = sq > eps * eps
    return jnp.where(nonzero, jnp.sqrt(jnp.where(nonzero, sq, 1.0)), 0.0)
