"""Contact estimators between the F/T sensor and the controller (SPEC §8).

An estimator is a pair of pure functions in the Optax style: ``init() -> state`` and
``step(state, raw, truth) -> (state, wrench)``, where ``raw`` is the (6,) sensor reading
and ``truth`` the (3,) wrench a rigid bumper would transmit. The output is the (3,)
estimate (F_xS, F_yS, M_zS) the controller uses. Estimators are chosen by name.

- ``ideal``: the true contact wrench through the rigid-bumper model, plus the sensor's
  white noise (no estimator removes that). This is what a perfect learned estimator gives.

The learned estimators (the paper's LSTM over a 6-sample window, and the SVR) plug in here
with their window as the state.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp


class Estimator(NamedTuple):
    init: Callable[[], object]
    step: Callable[[object, jnp.ndarray, jnp.ndarray, jnp.ndarray], tuple]


def _ideal_init():
    return ()


def _ideal_step(state, raw, truth, noise):
    """noise: (3,) the sensor's white noise on (F_x, F_y, M_z) for this sample."""
    return state, truth + noise


ESTIMATORS = {"ideal": Estimator(_ideal_init, _ideal_step)}


def get_estimator(name: str) -> Estimator:
    if name not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {sorted(ESTIMATORS)}, got {name!r}")
    return ESTIMATORS[name]
