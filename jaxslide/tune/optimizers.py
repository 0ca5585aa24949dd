"""The optimisers of the unconstrained gains z, each a pair of pure functions (Optax-style).

An :class:`Optimizer` is ``init(z0) -> state`` and ``step(state, scenarios) -> (state,
objective)``: one optimiser step on one minibatch, returning the training objective it saw.
Every state is a small NamedTuple pytree whose field ``z`` (G,) holds the current gains, so
the tuning loop (:func:`jaxslide.tune.tuner.tune`) checkpoints, evaluates and resumes any of
them the same way, without knowing which one runs. Hyper-parameters go to the factory.

- :func:`adam`: Adam on a gradient estimate (optax), after a global-norm clip, with z kept
  inside the range of the sin reparametrisation (:mod:`jaxslide.tune.gains`).
- :func:`cmaes`: CMA-ES (evosax), one generation of ``population`` candidates per step,
  scored on the step's minibatch; its state (mean, step size, paths, covariance) is a pytree,
  and ask and tell run jitted. z is not clipped: u(z) = (1 + sin z) / 2 folds any z back into
  the range.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax


class Optimizer(NamedTuple):
    """init: z0 (G,) -> state;  step: (state, scenarios) -> (state, training objective ());
    candidates: objective evaluations per scenario and step (1 for a gradient step, the
    population for CMA-ES), to count scenario rollouts."""

    init: Callable[[jax.Array], Any]
    step: Callable[[Any, Any], tuple[Any, jax.Array]]
    candidates: int


class AdamState(NamedTuple):
    z: jax.Array  # (G,) the current unconstrained gains
    adam: optax.OptState  # clip_by_global_norm's (empty) and Adam's: count (), mu, nu (G,)


def adam(value_and_grad, learning_rate, gradient_clip: float, z_range) -> Optimizer:
    """Adam on ``value_and_grad(z, scenarios) -> (objective, gradient (G,))``.

    learning_rate: a float or an optax schedule;  gradient_clip: global-norm clip of the
    gradient;  z_range: (lo, hi) z is clipped to after each step (past ±π/2, u(z) folds back
    inside the range: the clip keeps momentum from carrying z there).
    A non-finite gradient raises FloatingPointError (the step is not jitted as a whole: the
    gradient is, the update is a few element-wise operations on G numbers).
    """
    transform = optax.chain(optax.clip_by_global_norm(gradient_clip),
                            optax.adam(learning_rate))
    lo, hi = z_range

    def init(z0) -> AdamState:
        return AdamState(z0, transform.init(z0))

    def step(state: AdamState, scenarios) -> tuple[AdamState, jax.Array]:
        value, grad = value_and_grad(state.z, scenarios)
        if not bool(jnp.all(jnp.isfinite(grad))):
            raise FloatingPointError(f"non-finite gradient {np.asarray(grad)}")
        updates, adam_state = transform.update(grad, state.adam, state.z)
        z = jnp.clip(optax.apply_updates(state.z, updates), lo, hi)
        return AdamState(z, adam_state), value

    return Optimizer(init, step, 1)


class CMAESState(NamedTuple):
    z: jax.Array  # (G,) the mean of the search distribution
    es: Any  # evosax CMA-ES state: mean, std, paths p_std, p_c (G,), C, B (G, G), D (G,),
    #          best_solution (G,), best_fitness (), generation_counter ()


def cmaes(population_value, dimension: int, population: int, sigma: float,
          seed: int) -> Optimizer:
    """CMA-ES on ``population_value(candidates (P, G), scenarios) -> (P,)`` objectives.

    dimension: G, the tuned gains;  population: P candidates per generation;  sigma: the
    initial step size on z;  seed: of the candidates' draws (generation g draws from
    fold_in(key(seed), g): a resumed run draws what the uninterrupted one would).
    The step's training objective is the mean over the generation's candidates.
    """
    # Imported here: evosax runs JAX operations when imported, which would start JAX's
    # backends before the command line has split the CPU (jaxslide.startup).
    from evosax.algorithms import CMA_ES

    strategy = CMA_ES(population_size=population, solution=jnp.zeros(dimension))
    params = strategy.default_params.replace(std_init=jnp.asarray(sigma))
    key = jax.random.PRNGKey(seed)

    @jax.jit
    def ask(es):
        return strategy.ask(jax.random.fold_in(key, es.generation_counter), es, params)

    @jax.jit
    def tell(candidates, values, es):
        es, _ = strategy.tell(jax.random.fold_in(key, es.generation_counter), candidates,
                              values, es, params)
        return es, jnp.mean(values)

    def init(z0) -> CMAESState:
        es = strategy.init(key, jnp.asarray(z0), params)
        return CMAESState(es.mean, es)

    def step(state: CMAESState, scenarios) -> tuple[CMAESState, jax.Array]:
        candidates, es = ask(state.es)
        values = population_value(candidates.astype(state.z.dtype), scenarios)
        es, value = tell(candidates, values, es)
        return CMAESState(es.mean, es), value

    return Optimizer(init, step, population)
