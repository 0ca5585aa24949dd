"""The sensor noise drawn a chunk at a time (jaxslide/noise.py, simulate.scan_periods) is
jax.random.normal(key, (T, 6)) bit for bit, fed to the right periods, whatever the horizon."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide import simulate
from jaxslide.noise import normal_rows


def keys(count):
    return jnp.asarray(np.random.default_rng(7).integers(0, 2**32, (count, 2), dtype=np.uint32))


@pytest.mark.parametrize("x64", [False, True])
def test_rows_equal_jax_random_normal_bit_for_bit(x64):
    with jax.enable_x64(x64):
        dtype = jnp.result_type(float)
        rows = jax.jit(normal_rows, static_argnums=(2, 3))
        for key in keys(3):
            full = np.asarray(jax.random.normal(key, (301, 6), dtype))
            for start, count in ((0, 301), (0, 32), (45, 32), (269, 32), (300, 1)):
                got = np.asarray(rows(key, start, count, 6))
                assert got.dtype == full.dtype
                np.testing.assert_array_equal(got, full[start:start + count])
            # another width, as the rows of a (T, 3) draw
            np.testing.assert_array_equal(np.asarray(rows(key, 5, 4, 3)),
                                          np.asarray(jax.random.normal(key, (9, 3), dtype))[5:])


@pytest.mark.parametrize("n_steps", [1, 7, simulate.NOISE_CHUNK, 2 * simulate.NOISE_CHUNK,
                                     3 * simulate.NOISE_CHUNK + 5])
@pytest.mark.parametrize("unroll", [1, 4])
def test_scan_periods_feeds_each_period_its_row(n_steps, unroll):
    key = keys(1)[0]

    def body(count, noise):  # the carry counts the periods; each period returns its row
        return count + 1, (count, noise)

    count, (index, seen) = jax.jit(lambda k: simulate.scan_periods(
        body, jnp.int32(0), k, n_steps, unroll))(key)
    assert int(count) == n_steps
    np.testing.assert_array_equal(np.asarray(index), np.arange(n_steps))
    np.testing.assert_array_equal(np.asarray(seen), np.asarray(jax.random.normal(key, (n_steps, 6))))


def test_unsupported_prng_settings_are_refused():
    from jaxslide.noise import check_supported

    check_supported()
    with jax.threefry_partitionable(False):
        with pytest.raises(RuntimeError, match="jax_threefry_partitionable"):
            check_supported()
