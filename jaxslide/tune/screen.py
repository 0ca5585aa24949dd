"""The start of a tuning run: the best of a quasi-random screen of the gain ranges."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax.numpy as jnp
import numpy as np

from jaxslide.tune import gains as gain_map
from jaxslide.tune.streams import screening_batch

if TYPE_CHECKING:
    from jaxslide.config import TuneConfig


def screen_start(config: TuneConfig, z0, population_value):
    """(z, candidates, values): the best of the starting point z0 and ``screen`` scrambled
    Sobol points u ∈ (0, 1)^G of the tuned gains' ranges (z from :func:`gains.from_unit`),
    scored by the training objective on :func:`screening_batch`. The objective of these gains
    is not unimodal (on ``configs/tune.toml`` it has a basin at F_n near its upper bound,
    next to the paper's gains, and a lower one at F_n = F_a + 5 N with a light, fast law),
    and a local method stays in the basin it starts in; the screen picks the basin, the
    optimiser refines it.
    """
    from scipy.stats import qmc

    s = config.settings
    sobol = qmc.Sobol(d=len(s.gains), scramble=True, seed=s.seed)
    u = sobol.random_base2(int(np.ceil(np.log2(s.screen))))[:s.screen]  # a prefix of 2^m
    candidates = np.concatenate([np.asarray(z0)[None], gain_map.from_unit(u)])
    candidates = jnp.asarray(candidates, z0.dtype)
    values = np.asarray(population_value(candidates, screening_batch(config)))
    return candidates[int(np.argmin(values))], candidates, values
