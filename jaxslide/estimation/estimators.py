"""Contact estimators between the F/T sensor and the controller (SPEC §8).

An estimator is a pair of pure functions in the Optax style, chosen by name:
``init(weights) -> state`` and ``step(weights, state, raw, truth, noise) -> (state, wrench)``.
``raw`` is the (6,) sensor reading (F_x, F_y, F_z, M_x, M_y, M_z) with its offset removed (as
the runtime's start-up calibration does), ``truth`` the (3,) wrench a rigid bumper would
transmit and ``noise`` the sensor's (3,) white noise on (F_x, F_y, M_z) for this sample. The
output is the (3,) estimate (F_xS, F_yS, M_zS) the controller uses. ``weights`` is
``SimParams.estimator``: a pytree of leaves, so gradients reach the learned weights.

- ``ideal``: the true contact wrench through the rigid-bumper model plus the sensor's white
  noise (no estimator removes that): what a perfect learned estimator gives. No weights.
- ``raw``: the sensor's own (F_x, F_y, M_z), uncorrected: what the controller sees without a
  learned estimator (the bypass and the lag of SPEC §6 included). No weights.
- ``lstm``: the paper's LSTM over the last 6 samples (:mod:`jaxslide.estimation.lstm`, in
  its fused form :func:`~jaxslide.estimation.lstm.lstm_step_fused`); the state is the (6, 6)
  window, zeros before the first sample as on the robot. Weights:
  :class:`~jaxslide.estimation.lstm.LSTMWeights` (trained or imported from the published
  TFLite model).
- ``svr``: the three ν-SVRs on the current sample (:mod:`jaxslide.estimation.svr`). Weights:
  :class:`~jaxslide.estimation.svr.SVREstimator`.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from jaxslide.estimation import lstm, svr


class Estimator(NamedTuple):
    init: Callable[[object], object]
    step: Callable[[object, object, jnp.ndarray, jnp.ndarray, jnp.ndarray], tuple]
    #: The type ``SimParams.estimator`` must have (None: the estimator takes no weights).
    weights_type: type | None = None


def _no_state(weights):
    return ()


def _ideal_step(weights, state, raw, truth, noise):
    return state, truth + noise


def _raw_step(weights, state, raw, truth, noise):
    return state, jnp.stack([raw[0], raw[1], raw[5]])


def _lstm_init(weights):
    return lstm.empty_window(jnp.result_type(float))


def _lstm_step(weights, window, raw, truth, noise):
    window, estimate = lstm.lstm_step_fused(weights, window, raw)
    return window, estimate.astype(raw.dtype)


def _lstm_flax_step(weights, window, raw, truth, noise):
    window, estimate = lstm.lstm_step(weights, window, raw)
    return window, estimate.astype(raw.dtype)


#: ``lstm`` with the Flax model (:func:`~jaxslide.estimation.lstm.lstm_step`) instead of its
#: fused form; the same state. Not a registered stage: the reference that the ``lstm`` stage
#: is checked against (tests/test_lstm_fast.py) and timed against
#: (benchmarks/bench_estimator.py).
LSTM_FLAX = Estimator(_lstm_init, _lstm_flax_step, lstm.LSTMWeights)


def _svr_step(weights, state, raw, truth, noise):
    return state, svr.predict(weights, raw).astype(raw.dtype)


ESTIMATORS = {
    "ideal": Estimator(_no_state, _ideal_step),
    "raw": Estimator(_no_state, _raw_step),
    "lstm": Estimator(_lstm_init, _lstm_step, lstm.LSTMWeights),
    "svr": Estimator(_no_state, _svr_step, svr.SVREstimator),
}


def get_estimator(name: str) -> Estimator:
    if name not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {sorted(ESTIMATORS)}, got {name!r}")
    return ESTIMATORS[name]


def check_estimator_weights(name: str, weights) -> None:
    """Raise a clear error before tracing when ``weights`` does not suit estimator ``name``."""
    expected = get_estimator(name).weights_type
    if expected is None:
        return
    if not isinstance(weights, expected):
        got = "no weights" if weights is None else type(weights).__name__
        raise ValueError(f"estimator {name!r} needs SimParams.estimator to be "
                         f"{expected.__name__} (load them with the estimator's load function or "
                         f"give estimator_weights in the config), got {got}")
