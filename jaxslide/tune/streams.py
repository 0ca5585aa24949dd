"""The seeded scenario streams of a tuning run: one fresh minibatch per optimiser step, and
the held-out, test and screening sets, each from its own seed (tune.seed, key), so that no
set is ever drawn from another's stream. With a hard set (``[tune] hard_set``, ``jaxslide
tune --hard-set``) its scenarios are appended to every minibatch (not to the screening or
held-out sets: the held-out score stays that of the config's distribution)."""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.model.scenarios import generate_scenarios
from jaxslide.sharding import shard_scenarios

if TYPE_CHECKING:
    from jaxslide.config import TuneConfig


#: Scenario streams beside the minibatches (keys 0, 1, ...: the optimiser steps).
HELD_OUT_STREAM, TEST_STREAM, SCREEN_STREAM = 2**31 - 1, 2**31 - 2, 2**31 - 3


def _draw(config: TuneConfig, key: int, count: int | None = None):
    seed = int(np.random.SeedSequence([config.settings.seed, key]).generate_state(1)[0])
    return generate_scenarios(dataclasses.replace(
        config.run.scenarios, seed=seed % 2**31, count=count or config.run.scenarios.count))


def scenario_stream(config: TuneConfig, key: int, count: int | None = None):
    """The config's scenario distribution drawn from seed (tune.seed, key): ``count``
    scenarios (default: the per-step count), split over the devices (a no-op on one device;
    :mod:`jaxslide.sharding`)."""
    return shard_scenarios(_draw(config, key, count))


def minibatch(config: TuneConfig, step: int):
    """The scenarios of optimiser step ``step``: a fresh draw, seeded by (seed, step), then
    the hard set's K scenarios where the config has one (count + K in all)."""
    hard = getattr(config, "hard_set", None)
    if not hard:
        return scenario_stream(config, step)
    from jaxslide.safety.falsify import hard_set_scenarios

    batch = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), _draw(config, step),
                                   hard_set_scenarios(hard))
    return shard_scenarios(batch)


def screening_batch(config: TuneConfig):
    """The scenarios of the screening (its own seed stream, like the held-out set)."""
    return scenario_stream(config, SCREEN_STREAM)


def held_out(config: TuneConfig):
    """The held-out evaluation set: its own seed stream, never used for a training step."""
    return scenario_stream(config, HELD_OUT_STREAM, config.settings.eval_count)
