"""Rows of a scenario's sensor-noise draw, computed a chunk at a time.

A scenario's sensor noise is ``jax.random.normal(key, (T, 6))`` (T control periods; SPEC §6):
one standard-normal 6-vector per period. Drawn whole before the loop it costs
T × 6 × 4 bytes and as much again for each of threefry's temporaries, per scenario: about
0.2 MB for a 10 s horizon, 200 GB for a million scenarios. :func:`normal_rows` gives rows
``start … start + count - 1`` of that same array, bit for bit, without the others, so the
simulation loop draws one chunk of periods at a time (:data:`jaxslide.simulate.NOISE_CHUNK`)
and the memory no longer grows with the horizon.

It relies on JAX's partitionable threefry (``jax_threefry_partitionable``, the default), in
which element i of a draw is threefry-2x32 of the key and the 64-bit counter i alone, and
repeats ``jax.random.uniform``'s and ``normal``'s conversion of those bits; the test
``tests/test_noise.py`` checks it against ``jax.random.normal`` bit for bit, so a JAX version
that draws differently fails there, and :func:`check_supported` stops before a simulation
would silently use other numbers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend.random import threefry2x32_p


def check_supported() -> None:
    """Raise where JAX's draws are not partitionable threefry (the scheme :func:`normal_rows`
    reproduces)."""
    if not jax.config.jax_threefry_partitionable:
        raise RuntimeError("jaxslide draws the sensor noise in chunks, which reproduces "
                           "jax.random.normal only with jax_threefry_partitionable = True (the "
                           "default); it was set to False")
    if jax.config.jax_default_prng_impl != "threefry2x32":
        raise RuntimeError(f"jaxslide's sensor noise needs the threefry2x32 PRNG; "
                           f"jax_default_prng_impl is {jax.config.jax_default_prng_impl!r}")


def _bits(key, counter_hi, counter_lo, width: int):
    """Random bits of ``width`` (32 or 64) for the given 64-bit counters, as JAX's
    partitionable threefry draws them."""
    bits1, bits2 = threefry2x32_p.bind(key[0], key[1], counter_hi, counter_lo)
    if width == 32:
        return bits1 ^ bits2
    return (lax.convert_element_type(bits1, np.uint64) << np.uint64(32)) | lax.convert_element_type(
        bits2, np.uint64)


def normal_rows(key, start, count: int, width: int, dtype=None) -> jnp.ndarray:
    """Rows ``start … start + count - 1`` of ``jax.random.normal(key, (T, width), dtype)``
    for any T ≥ start + count: (count, width), bit for bit.

    key: (2,) uint32 raw key (``Scenarios.key``);  start: () integer, may be traced;
    count, width: static;  dtype: float32 or float64 (default: JAX's default float).
    """
    dtype = jnp.dtype(jnp.result_type(float) if dtype is None else dtype)
    finfo = jnp.finfo(dtype)
    nbits, nmant = finfo.bits, finfo.nmant
    if nbits not in (32, 64):
        raise TypeError(f"normal_rows: float32 or float64 only, got {dtype}")
    # The flat index of each element in the (T, width) array, as a 64-bit counter (hi, lo).
    first = jnp.asarray(start, np.uint32) * np.uint32(width)
    lo = first + lax.iota(np.uint32, count * width)
    # The low word wraps past 2**32 only for draws of over 4e9 numbers (T > 7e8 periods).
    hi = jnp.zeros_like(lo)
    bits = _bits(jnp.asarray(key, np.uint32), hi, lo, nbits)
    uint = bits.dtype
    # jax.random.uniform(key, shape, dtype, nextafter(-1, 0), 1): a random mantissa with
    # exponent 0 gives [1, 2); shifted and scaled to [lo, hi), then clipped at lo.
    float_bits = lax.shift_right_logical(bits, jnp.array(nbits - nmant, uint))
    float_bits = lax.bitwise_or(float_bits, jnp.asarray(np.array(1.0, dtype).view(uint), uint))
    floats = lax.bitcast_convert_type(float_bits, dtype) - jnp.array(1.0, dtype)
    low = np.nextafter(np.array(-1.0, dtype), np.array(0.0, dtype), dtype=dtype)
    high = np.array(1.0, dtype)
    low_arr, high_arr = jnp.asarray(low, dtype), jnp.asarray(high, dtype)
    uniform = lax.max(low_arr, floats * (high_arr - low_arr) + low_arr)
    normal = lax.mul(jnp.asarray(np.sqrt(2), dtype), lax.erf_inv(uniform))
    return normal.reshape(count, width)
