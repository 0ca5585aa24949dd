"""The seeded scenario streams of a tuning run: one fresh minibatch per optimiser step, and
the held-out, test and screening sets, each from its own seed (tune.seed, key), so that no
set is ever drawn from another's stream."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from jaxslide.model.scenarios import generate_scenarios
from jaxslide.sharding import shard_scenarios

if TYPE_CHECKING:
    from jaxslide.config import TuneConfig


#: Scenario streams beside the minibatches (keys 0, 1, ...: the optimiser steps).
HELD_OUT_STREAM, TEST_STREAM, SCREEN_STREAM = 2**31 - 1, 2**31 - 2, 2**31 - 3


def scenario_stream(config: TuneConfig, key: int, count: int | None = None):
    """The config's scenario distribution drawn from seed (tune.seed, key): ``count``
    scenarios (default: the per-step count), split over the devices (a no-op on one device;
    :mod:`jaxslide.sharding`)."""
    seed = int(np.random.SeedSequence([config.settings.seed, key]).generate_state(1)[0])
    return shard_scenarios(generate_scenarios(dataclasses.replace(
        config.run.scenarios, seed=seed % 2**31, count=count or config.run.scenarios.count)))


def minibatch(config: TuneConfig, step: int):
    """The scenarios of optimiser step ``step``: a fresh draw, seeded by (seed, step)."""
    return scenario_stream(config, step)


def screening_batch(config: TuneConfig):
    """The scenarios of the screening (its own seed stream, like the held-out set)."""
    return scenario_stream(config, SCREEN_STREAM)


def held_out(config: TuneConfig):
    """The held-out evaluation set: its own seed stream, never used for a training step."""
    return scenario_stream(config, HELD_OUT_STREAM, config.settings.eval_count)
