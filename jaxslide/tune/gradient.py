"""The training gradient of the objective with respect to the unconstrained gains z.

:func:`clipped_gradient` (``scenario_clip`` < 1, the default): each scenario's gradient in
forward mode (one tangent per tuned gain: memory does not grow with the horizon), clipped to
a quantile of the batch's gradient norms before averaging; with ``scenario_clip = 1``,
:func:`training_gradient` is the plain ``value_and_grad`` of the objective with each control
period rematerialised (``jax.checkpoint``: memory ∝ horizon × carry).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from jaxslide.simulate import SimConfig, SimParams
from jaxslide.tune.objective import (aggregate, effective_objective, eval_sim, make_objective,
                                     training_params, training_sim)

if TYPE_CHECKING:
    from jaxslide.config import TuneConfig


def clipped_gradient(config: TuneConfig, params: SimParams, sim: SimConfig):
    """g(z, scenarios) -> (objective, gradient): the objective's gradient with each
    scenario's share clipped, jittable.

    Through 10 s of contact the per-scenario gradients are heavy-tailed, and the few largest
    (chaotic contact sequences, whose gradient describes the objective only over a tiny
    neighbourhood) set the sign of the batch mean. Near the optimum (a light, fast law) more
    than a tenth of the scenarios are chaotic (their gradients are huge and not reproducible:
    they change with the compilation's rounding), so a 90 % clip lets them through; clipped at
    the median (``scenario_clip = 0.5``, the default) the batch gradient points downhill at the
    paper's gains, half-way and near the optimum (``benchmarks/gradient_quality.py`` measures
    the cosine with the exact objective's secant; the table is in the README's tuning section).

    So: the per-scenario Jacobian J (N, G) of the costs in forward mode (one tangent per tuned
    gain), the scenario weights w = ∂ aggregate / ∂ costs (1/N for the mean; CVaR: the worst
    scenarios), contributions c_i = N w_i J_i, each clipped to norm ≤ the ``scenario_clip``
    quantile of the non-zero ‖c_i‖, and their mean. With [tune.plants] the rows are the
    (plants × scenarios) costs of :func:`make_objective`, N = K × scenarios, clipped alike.
    """
    objective = make_objective(config, params, sim)
    quantile = config.settings.scenario_clip
    combine = effective_objective(config)

    def costs(z, scenarios):
        return objective(z, scenarios)[1][0]

    def g(z, scenarios):
        basis = jnp.eye(z.shape[0], dtype=z.dtype)
        c, jac = jax.vmap(lambda v: jax.jvp(lambda z: costs(z, scenarios), (z,), (v,)),
                          out_axes=(None, 1))(basis)
        value, weights = jax.value_and_grad(lambda c: aggregate(combine, c))(c)
        share = c.shape[0] * weights[:, None] * jac
        norm = jnp.linalg.norm(share, axis=1)
        active = weights > 0
        limit = jnp.nanquantile(jnp.where(active, norm, jnp.nan), quantile)
        scale = jnp.where(norm > limit, limit / jnp.maximum(norm, 1e-30), 1.0)
        return value, jnp.mean(share * scale[:, None], axis=0)

    return g


def training_gradient(config: TuneConfig):
    """Jitted g(z, scenarios) -> (training objective, gradient) of ``config``: the clipped
    forward-mode gradient if ``tune.scenario_clip`` < 1 (forward mode keeps no residuals, so
    it runs without remat), else the plain reverse-mode gradient (with remat)."""
    params = training_params(config)
    if config.settings.scenario_clip < 1.0:
        return jax.jit(clipped_gradient(config, params, eval_sim(config)))
    objective = make_objective(config, params, training_sim(config))
    return jax.jit(jax.value_and_grad(lambda z, sc: objective(z, sc)[0]))
