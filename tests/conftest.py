"""Shared fixtures: small scenario batches and tolerances; one compilation cache per run.

Many tests compile the same programs (each ``tune`` run, each command-line call, each
subprocess builds its jitted functions anew): XLA's persistent compilation cache, in a
temporary folder of this test run (set before JAX starts, so the subprocesses the tests
start inherit it, as do pytest-xdist's workers: conftest is loaded in the controlling
process before they start, so all share one folder), compiles each of them once. The folder is removed when the run ends, so
no run sees another's entries.
"""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="jaxslide-tests-xla-")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ.update(JAX_COMPILATION_CACHE_DIR=_CACHE,
                      JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                      JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jaxslide.model.scenarios import BEHAVIOURS, PEDESTRIAN_TYPES, build_scenarios  # noqa: E402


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
