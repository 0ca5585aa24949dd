"""Shared fixtures: small scenario batches and tolerances."""

import os
from pathlib import Path

import numpy as np
import pytest

from jaxslide.model.scenarios import BEHAVIOURS, PEDESTRIAN_TYPES, build_scenarios


def head_on_scenarios(speeds, angle=np.pi / 6, approach_time=0.3, behaviour="static",
                      ped_type="adult", seed=0):
    """Static-person scenarios like Experiment A, contact after `approach_time` seconds."""
    speeds = np.atleast_1d(np.asarray(speeds, float))
    n = speeds.size
    rng = np.random.default_rng(seed)
    return build_scenarios(
        speed=speeds, angle=np.broadcast_to(angle, (n,)).astype(float),
        behaviour=np.full(n, BEHAVIOURS.index(behaviour)),
        ped_types=np.full((n, 1), PEDESTRIAN_TYPES.index(ped_type)),
        walk_velocity=np.tile([[-0.5, 0.0]], (n, 1)),
        jitter=np.zeros((n, 1)), friction=np.full(n, 0.3), offset=rng.normal(size=(n, 6)),
        keys=rng.integers(0, 2**32, (n, 2), dtype=np.uint32), approach_time=approach_time)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def reference_dir() -> Path:
    """The paper's published models: ``$JAXSLIDE_REFERENCE`` or ``../shared/reference``."""
    env = os.environ.get("JAXSLIDE_REFERENCE")
    return Path(env) if env else Path(__file__).parents[1].parent / "shared" / "reference"
