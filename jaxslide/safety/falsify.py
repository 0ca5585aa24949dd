"""Falsification: the worst collision of a gain set, found by gradient ascent on the scenario.

``jaxslide falsify --gains FILE|paper --config configs/default.toml --out DIR`` searches the
collision family's scenario parameters (``family = "collision"``,
:func:`jaxslide.model.scenarios.build_scenarios`) for the collision a gain set handles worst,
and compares what it finds with the worst of as many random scenarios.

**The differentiable scenario.** :func:`build_scenarios` places the pedestrians in NumPy, so no
gradient flows from the speed or the impact angle to where the pedestrian stands.
:func:`place` is its JAX twin for one pedestrian type and one behaviour per search (static,
walking or adversarial; fixed: discrete), as a function of continuous parameters
(:data:`PARAMETERS`); :func:`reference_scenarios` builds the same batch through
:func:`build_scenarios` itself (the test compares every field). Three parameters are not
inputs of :func:`build_scenarios` and are applied on top of its output, in both:
``pedestrian_mass`` (the generator takes the mass from ``PEDESTRIAN_BODY``),
``damping_jitter`` (the generator jitters the stance stiffness only) and ``step_delay`` (the
generator starts the adversarial step so that its anchor arrives with the robot).

**The ranges** (:func:`parameter_ranges`), from the config's ``[scenarios]`` where it has one:

============================  =====================================================  ========
parameter                     range                                                  unit
============================  =====================================================  ========
``nominal_speed``             ``speed_range``, else [min, max] of ``speeds``          m/s
``impact_angle``              ``impact_angle_range`` (γ₀)                            rad
``pedestrian_mass``           the type's ``PEDESTRIAN_BODY`` mass × (1 ± 0.25)        kg
``stance_jitter``             ± ``jitter`` (stance stiffness × (1 + j)); braced      -
``damping_jitter``            ± ``jitter`` (stance damping × (1 + j))                -
``friction``                  ``friction_range``                                     -
``walking_speed``             ``walking_speed_range``; walking                       m/s
``walking_heading``           π ± 0.5 (the generator's spread, towards the robot)    rad
``step_speed``                ``adversarial_step_speed`` × [0.75, 1.5]; adversarial  m/s
``step_delay``                [-0.3, 0.3] (start of the step after the nominal one)  s
``bystander<i>_ahead``,       the generator's draws u ∈ [-1, 1] (1.2–2.5 m ahead,    -
``bystander<i>_lateral``      0.9–1.6 m aside; the sign of u is the side)
============================  =====================================================  ========

Why those without a config field: the mass ±25 % (:data:`MASS_SPREAD`) spans roughly the 5th
to 95th percentile of adult body mass around the table's 80 kg (60–100 kg; the child's
22.5–37.5 kg around 30 kg); the damping shares the stiffness's ``jitter`` (the table gives one
value for each, measured together); the step speed from a brisk 1.5 m/s side step to a 3 m/s
lunge around the config's 2 m/s, and the step delay ±0.3 s about the braced body's lag of
0.23–0.35 s behind its anchor (README, "Pedestrians"), so that a step may start early enough
for the body to arrive with the robot; the lower bound of the delay is raised where it would
start the step before t = 0. A range of zero width (one speed, ``jitter = 0``) fixes its
parameter. Bystanders have the searched type, the table's stance (no jitter) and stand still.

**The unconstrained space.** Each parameter is ``lo + (hi - lo) σ(z)`` (σ the logistic
function; :func:`from_unconstrained`, inverse :func:`to_unconstrained`): every z is inside the
box, and a maximum on a bound is approached as z → ±∞ (Adam moves z by about its step per
iteration, so a bound is reached to within a fraction e^(-|z|) of the range).

**Objectives** (:data:`OBJECTIVES`, maximised; :func:`objective_of`):

- ``peak_force``: the peak bumper force [N], taken as it is (``Metrics.peak_force``, a running
  max): its gradient is the gradient of the force at the sample that attains the max (the max
  of smooth functions of the parameters is continuous, and differentiable where the argmax is
  unique); checked against central finite differences in float64;
- ``time_above``: the smooth time above the ISO/TS 15066 limits: soft time above the
  quasi-static limit plus the impulses above the quasi-static and transient limits each
  divided by its limit (the time that impulse would take at twice the limit) [s]; all three
  continuous in the parameters;
- ``bystander_impulse``: the impulse on the bystanders [N·s] (needs ``bystanders ≥ 1``).

**The search** (:func:`falsify`): Adam (optax) on z from R random restarts (their first
iterates uniform in the box, so that the first iteration *is* R random scenarios), all
restarts in one ``simulate`` call per iteration (vmap over the batch), the gradient in the
controller's ``smooth`` mode, and every iterate re-evaluated in ``exact`` mode; the worst of
each restart is its best exact-mode iterate. Each restart keeps its sensor offset and noise
key (common random numbers: the objective is a deterministic function of z). **Counting**: a
value-and-gradient rollout of one scenario counts as one rollout, and so does its exact-mode
re-evaluation, so the search spends 2 R S rollouts; the random baseline draws 2 R S scenarios
uniformly in the same box (own offsets and keys) and keeps the worst. ``falsify.json`` has the
best-so-far curves of both against rollouts.

**Hard sets.** ``DIR/worst.json`` (:func:`write_hard_set`, read by :func:`read_hard_set`) holds
the top-K scenarios' parameters, offsets and keys; ``jaxslide tune --hard-set FILE`` (or
``[tune] hard_set``) adds them to every training batch (:func:`hard_set_scenarios`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.checkpoint import write_text_atomic
from jaxslide.geometry import QOLO_BUMPER_OFFSET, QOLO_BUMPER_RADIUS
from jaxslide.metrics import METRIC_NAMES, Metrics
from jaxslide.model.params import (ISO_LOWER_LEG_QUASI_STATIC_LIMIT,
                                   ISO_LOWER_LEG_TRANSIENT_LIMIT, ISO_SHIN_STIFFNESS)
from jaxslide.model.scenarios import (BEHAVIOURS, PEDESTRIAN_BODY, PEDESTRIAN_TYPES,
                                      ScenarioConfig, Scenarios, build_scenarios)
from jaxslide.ranges import SCENARIOS
from jaxslide.tune.sensitivity.study import jsonable
from jaxslide.validate import ConfigError

OBJECTIVES = ("peak_force", "time_above", "bystander_impulse")
#: Unit of each objective.
OBJECTIVE_UNITS = {"peak_force": "N", "time_above": "s", "bystander_impulse": "N·s"}
#: Relative spread of the pedestrian's mass around its PEDESTRIAN_BODY value.
MASS_SPREAD = 0.25
#: Spread of the walking heading around π (towards the robot) [rad]: the generator's.
WALK_HEADING_SPREAD = 0.5
#: The adversarial step speed's range as factors of ``adversarial_step_speed``.
STEP_SPEED_FACTORS = (0.75, 1.5)
#: Largest shift of the adversarial step's start [s].
STEP_DELAY = 0.3
#: Initial and re-drawn parameters keep u = σ(z) this far inside [0, 1].
BOUND_MARGIN = 1e-4

#: Every parameter: unit, the behaviours it applies to ("all": each), and what it is.
PARAMETERS = {
    "nominal_speed": ("m/s", "all", "planner speed |ẋ_u|"),
    "impact_angle": ("rad", "all", "design contact angle γ₀"),
    "pedestrian_mass": ("kg", "all", "mass of pedestrian 0"),
    "stance_jitter": ("-", ("static", "adversarial"), "stance stiffness × (1 + j)"),
    "damping_jitter": ("-", "all", "stance damping × (1 + j)"),
    "friction": ("-", "all", "bumper–clothing Coulomb μ"),
    "walking_speed": ("m/s", ("walking",), "walking speed"),
    "walking_heading": ("rad", ("walking",), "walking direction (π: towards the robot)"),
    "step_speed": ("m/s", ("adversarial",), "mean speed of the sideways step's anchor"),
    "step_delay": ("s", ("adversarial",), "start of the step after the nominal start"),
}


def bystander_names(bystanders: int) -> tuple[str, ...]:
    """Parameter names of the bystanders' placement draws (u ∈ [-1, 1])."""
    return tuple(f"bystander{i}_{axis}" for i in range(1, bystanders + 1)
                 for axis in ("ahead", "lateral"))


def parameter_ranges(config: ScenarioConfig, behaviour: str, pedestrian: str) -> dict:
    """name → (lo, hi) of every parameter of a search of ``behaviour`` with ``pedestrian``
    on ``config`` (see the module docstring for where each comes from)."""
    if config.speed_range is not None:
        speed = tuple(config.speed_range)
    else:
        speed = (min(config.speeds), max(config.speeds))
    mass = PEDESTRIAN_BODY[pedestrian]["mass"]
    out = {"nominal_speed": speed, "impact_angle": tuple(config.impact_angle_range),
           "pedestrian_mass": (mass * (1.0 - MASS_SPREAD), mass * (1.0 + MASS_SPREAD)),
           "stance_jitter": (-config.jitter, config.jitter),
           "damping_jitter": (-config.jitter, config.jitter),
           "friction": tuple(config.friction_range),
           "walking_speed": tuple(config.walking_speed_range),
           "walking_heading": (math.pi - WALK_HEADING_SPREAD, math.pi + WALK_HEADING_SPREAD)}
    lo_s, hi_s = (config.adversarial_step_speed * f for f in STEP_SPEED_FACTORS)
    lo_s, hi_s = max(lo_s, SCENARIOS["adversarial_step_speed"].lo), min(
        hi_s, SCENARIOS["adversarial_step_speed"].hi)
    out["step_speed"] = (lo_s, hi_s)
    # The step starts at t_c - 1 / step_speed + delay >= 0, t_c >= approach_time.
    earliest = config.approach_time - 1.0 / lo_s
    out["step_delay"] = (max(-STEP_DELAY, -earliest), STEP_DELAY)
    ranges = {}
    for name, (unit, applies, _) in PARAMETERS.items():
        if applies == "all" or behaviour in applies:
            ranges[name] = tuple(float(b) for b in out[name])
    for name in bystander_names(config.bystanders):
        ranges[name] = (-1.0, 1.0)
    return ranges


@dataclasses.dataclass(frozen=True)
class SearchSpace:
    """What one search varies (static: hashable, part of the jit key).

    behaviour, pedestrian: the discrete choices, fixed per search;  bystanders: count
    names: the searched parameters, in z's order;  lo, hi: their ranges
    fixed: (name, value) of the parameters whose range has zero width
    attractor_distance [m], approach_time [s], step_speed [m/s]: the config's scalars (the
        step speed where it is not searched)
    """

    behaviour: str
    pedestrian: str
    bystanders: int
    names: tuple[str, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    fixed: tuple[tuple[str, float], ...] = ()
    attractor_distance: float = 4.5
    approach_time: float = 1.0
    step_speed: float = 2.0

    @property
    def dim(self) -> int:
        return len(self.names)

    @property
    def n_pedestrians(self) -> int:
        return 1 + self.bystanders

    def ranges(self) -> dict:
        """name → (lo, hi), the fixed ones included."""
        out = {n: (lo, hi) for n, lo, hi in zip(self.names, self.lo, self.hi)}
        out.update({n: (v, v) for n, v in self.fixed})
        return out


def search_space(config: ScenarioConfig, behaviour: str, pedestrian: str) -> SearchSpace:
    """The search space of ``behaviour`` with ``pedestrian`` on the collision ``config``."""
    if config.family != "collision":
        raise ConfigError(f"scenarios.family = {config.family!r}: falsification searches the "
                          f"collision family (allowed: family = 'collision')")
    if behaviour not in BEHAVIOURS:
        raise ConfigError(f"behaviour {behaviour!r} is not one of {list(BEHAVIOURS)}")
    if pedestrian not in PEDESTRIAN_TYPES:
        raise ConfigError(f"pedestrian {pedestrian!r} is not one of {list(PEDESTRIAN_TYPES)}")
    ranges = parameter_ranges(config, behaviour, pedestrian)
    searched = [(n, lo, hi) for n, (lo, hi) in ranges.items() if hi > lo]
    fixed = tuple((n, lo) for n, (lo, hi) in ranges.items() if not hi > lo)
    return SearchSpace(behaviour=behaviour, pedestrian=pedestrian,
                       bystanders=config.bystanders, names=tuple(n for n, _, _ in searched),
                       lo=tuple(lo for _, lo, _ in searched),
                       hi=tuple(hi for _, _, hi in searched), fixed=fixed,
                       attractor_distance=config.attractor_distance,
                       approach_time=config.approach_time,
                       step_speed=config.adversarial_step_speed)


# ---------------------------------------------------------------------------------------
# The unconstrained space


def from_unconstrained(space: SearchSpace, z) -> dict:
    """Every parameter's (...,) values at z (..., D): lo + (hi - lo) σ(z) for the searched
    ones, the fixed ones broadcast (traceable)."""
    z = jnp.asarray(z)
    u = jax.nn.sigmoid(z)
    lo, hi = jnp.asarray(space.lo, z.dtype), jnp.asarray(space.hi, z.dtype)
    x = lo + (hi - lo) * u
    values = {n: x[..., i] for i, n in enumerate(space.names)}
    values.update({n: jnp.full(z.shape[:-1], v, z.dtype) for n, v in space.fixed})
    return values


def unit_values(space: SearchSpace, values: dict) -> np.ndarray:
    """(..., D) u = (x - lo) / (hi - lo) of the searched parameters in ``values``."""
    return np.stack([(np.asarray(values[n], float) - lo) / (hi - lo)
                     for n, lo, hi in zip(space.names, space.lo, space.hi)], -1)


def to_unconstrained(space: SearchSpace, values: dict, margin: float = BOUND_MARGIN) -> np.ndarray:
    """(..., D) z with :func:`from_unconstrained` (z) = ``values`` (clipped ``margin`` inside
    the box): z = logit(u)."""
    u = np.clip(unit_values(space, values), margin, 1.0 - margin)
    return np.log(u) - np.log1p(-u)


def random_unconstrained(space: SearchSpace, rng: np.random.Generator, count: int) -> np.ndarray:
    """(count, D) z whose parameters are uniform in the box."""
    u = rng.uniform(BOUND_MARGIN, 1.0 - BOUND_MARGIN, size=(count, space.dim))
    return np.log(u) - np.log1p(-u)


# ---------------------------------------------------------------------------------------
# The placement: JAX twin of build_scenarios, and the reference through it


def place(space: SearchSpace, values: dict, offset, keys) -> Scenarios:
    """The :class:`Scenarios` of N parameter sets (traceable): :func:`build_scenarios`'s
    placement (pedestrian 0 meets the bumper at γ₀ after ``approach_time``; module docstring)
    in JAX, then the parameters it does not take (mass, damping jitter, step delay).

    values: name → (N,) (every name of ``space.ranges()``);  offset: (N, 6);  keys: (N, 2)
    uint32. Floats in the default float type.
    """
    dtype = jnp.result_type(float)
    v = {k: jnp.asarray(x, dtype) for k, x in values.items()}
    speed, angle = v["nominal_speed"], v["impact_angle"]
    n, p = speed.shape[0], space.n_pedestrians
    body = PEDESTRIAN_BODY[space.pedestrian]
    zeros = jnp.zeros(n, dtype)
    t_c = jnp.maximum(space.approach_time, 0.3 / speed)
    reach = QOLO_BUMPER_RADIUS + body["radius"]
    meet = jnp.stack([speed * t_c + QOLO_BUMPER_OFFSET + reach * jnp.cos(angle),
                      reach * jnp.sin(angle)], -1)
    walking = space.behaviour == "walking"
    adversarial = space.behaviour == "adversarial"
    velocity0 = jnp.zeros((n, 2), dtype)
    step0 = jnp.zeros((n, 2), dtype)
    step_time0, duration0 = zeros, jnp.full(n, 0.5, dtype)
    if walking:
        heading = v["walking_heading"]
        velocity0 = v["walking_speed"][:, None] * jnp.stack([jnp.cos(heading),
                                                             jnp.sin(heading)], -1)
        position0 = meet - velocity0 * t_c[:, None]
    elif adversarial:
        position0 = meet + jnp.stack([zeros, jnp.sign(angle + 1e-9)], -1)
        step0 = meet - position0
        duration0 = 1.0 / v["step_speed"]
        step_time0 = t_c - duration0 + v["step_delay"]
    else:
        position0 = meet
    positions, velocities = [position0], [velocity0]
    for i in range(1, p):
        ua, ul = v[f"bystander{i}_ahead"], v[f"bystander{i}_lateral"]
        lateral = jnp.sign(ul + 1e-9) * (1.25 + 0.35 * jnp.abs(ul))
        positions.append(jnp.stack([1.85 + 0.65 * ua, lateral], -1))
        velocities.append(jnp.zeros((n, 2), dtype))

    def column(first, rest):  # (N, P): pedestrian 0's value, then the bystanders'
        return jnp.concatenate([jnp.broadcast_to(jnp.asarray(first, dtype), (n,))[:, None],
                                jnp.full((n, p - 1), rest, dtype)], 1)

    stiffness = 0.0 if walking else body["stance_stiffness"] * (1.0 + v["stance_jitter"])
    return Scenarios(
        nominal_speed=speed, impact_angle=angle,
        robot_pose=jnp.zeros((n, 3), dtype),
        attractor=jnp.stack([jnp.full(n, space.attractor_distance, dtype), zeros], -1),
        ped_position=jnp.stack(positions, 1), ped_velocity=jnp.stack(velocities, 1),
        ped_radius=jnp.full((n, p), body["radius"], dtype),
        ped_mass=column(v["pedestrian_mass"], body["mass"]),
        ped_body_stiffness=jnp.full((n, p), ISO_SHIN_STIFFNESS, dtype),
        ped_stance_stiffness=column(stiffness, body["stance_stiffness"]),
        ped_stance_damping=column(body["stance_damping"] * (1.0 + v["damping_jitter"]),
                                  body["stance_damping"]),
        ped_max_force=column(body["walking_force"] if walking else body["braced_force"],
                             body["braced_force"]),
        ped_step=jnp.concatenate([step0[:, None], jnp.zeros((n, p - 1, 2), dtype)], 1),
        ped_step_time=column(step_time0, 0.0), ped_step_duration=column(duration0, 0.5),
        ped_visible=column(0.0 if adversarial else 1.0, 1.0),
        ped_type=jnp.full((n, p), PEDESTRIAN_TYPES.index(space.pedestrian), jnp.int32),
        behaviour=jnp.full(n, BEHAVIOURS.index(space.behaviour), jnp.int32),
        friction=v["friction"], sensor_offset=jnp.asarray(offset, dtype),
        key=jnp.asarray(keys, jnp.uint32))


def reference_scenarios(space: SearchSpace, values: dict, offset, keys) -> Scenarios:
    """The same batch as :func:`place`, built by :func:`build_scenarios` (NumPy) and then
    given the three parameters it does not take: the reference of the twin test."""
    v = {k: np.asarray(x, float) for k, x in values.items()}
    n, p = v["nominal_speed"].shape[0], space.n_pedestrians
    walking = space.behaviour == "walking"
    adversarial = space.behaviour == "adversarial"
    walk = np.zeros((n, 2))
    if walking:
        walk = v["walking_speed"][:, None] * np.stack([np.cos(v["walking_heading"]),
                                                       np.sin(v["walking_heading"])], -1)
    jitter = np.zeros((n, p))
    if "stance_jitter" in v:
        jitter[:, 0] = v["stance_jitter"]
    bystander = np.zeros((n, p, 2))
    for i in range(1, p):
        bystander[:, i] = np.stack([v[f"bystander{i}_ahead"], v[f"bystander{i}_lateral"]], -1)
    step_speed = v["step_speed"] if adversarial else space.step_speed
    sc = build_scenarios(
        speed=v["nominal_speed"], angle=v["impact_angle"],
        behaviour=np.full(n, BEHAVIOURS.index(space.behaviour)),
        ped_types=np.full((n, p), PEDESTRIAN_TYPES.index(space.pedestrian)),
        walk_velocity=walk, jitter=jitter, friction=v["friction"], offset=np.asarray(offset),
        keys=np.asarray(keys, np.uint32), bystander=bystander,
        attractor_distance=space.attractor_distance, approach_time=space.approach_time,
        step_speed=step_speed)
    mass = np.array(sc.ped_mass)
    mass[:, 0] = v["pedestrian_mass"]
    damping = np.array(sc.ped_stance_damping)
    damping[:, 0] = damping[:, 0] * (1.0 + v["damping_jitter"])
    step_time = np.array(sc.ped_step_time)
    if adversarial:
        step_time[:, 0] = step_time[:, 0] + v["step_delay"]
    dtype = jnp.result_type(float)
    return sc.replace(ped_mass=jnp.asarray(mass, dtype),
                      ped_stance_damping=jnp.asarray(damping, dtype),
                      ped_step_time=jnp.asarray(step_time, dtype))


def scenarios_of(space: SearchSpace, z, offset, keys) -> Scenarios:
    """The scenarios at z (N, D) (traceable)."""
    return place(space, from_unconstrained(space, z), offset, keys)


# ---------------------------------------------------------------------------------------
# Objectives


def objective_of(name: str, metrics: Metrics) -> jnp.ndarray:
    """(N,) objective ``name`` of :data:`OBJECTIVES` (maximised; module docstring)."""
    if name == "peak_force":
        return metrics.peak_force
    if name == "time_above":
        return (metrics.soft_time_above_quasi_static
                + metrics.impulse_above_quasi_static / ISO_LOWER_LEG_QUASI_STATIC_LIMIT
                + metrics.impulse_above_transient / ISO_LOWER_LEG_TRANSIENT_LIMIT)
    if name == "bystander_impulse":
        return metrics.bystander_impulse
    raise ValueError(f"objective {name!r} is not one of {list(OBJECTIVES)}")


def check_objective(name: str, bystanders: int) -> str:
    """``name`` if it is an objective that the config's scenarios can have."""
    if name not in OBJECTIVES:
        raise ConfigError(f"--objective {name!r} is not one of {list(OBJECTIVES)}")
    if name == "bystander_impulse" and bystanders < 1:
        raise ConfigError(f"--objective bystander_impulse needs bystanders in the scenarios: "
                          f"the config has scenarios.bystanders = {bystanders} (allowed: "
                          f"bystanders >= 1 with this objective)")
    return name


def mode_params(params, mode: str):
    """``params`` (SimParams) with the controller in ``mode``."""
    return params.replace(controller=params.controller.replace(mode=mode))


def make_evaluators(space: SearchSpace, params, sim, objective: str):
    """(value_and_grad, evaluate), both jitted, of a batch z (R, D) with its offsets (R, 6)
    and keys (R, 2):

    - value_and_grad(z, offset, keys) -> ((R,) objective, (R, D) gradient) in the
      controller's smooth mode (each restart's gradient is that of its own row: the rows
      are independent scenarios), control periods rematerialised;
    - evaluate(z, offset, keys) -> ((R,) objective, Metrics) in exact mode.
    """
    from jaxslide.simulate import simulate

    smooth_params, exact_params = mode_params(params, "smooth"), mode_params(params, "exact")
    grad_sim = dataclasses.replace(sim, remat=True, record=False)
    eval_sim = dataclasses.replace(sim, remat=False, record=False)

    def smooth_total(z, offset, keys):
        m = simulate(smooth_params, scenarios_of(space, z, offset, keys), grad_sim).metrics
        values = objective_of(objective, m)
        return jnp.sum(values), values

    @jax.jit
    def value_and_grad(z, offset, keys):
        (_, values), g = jax.value_and_grad(smooth_total, has_aux=True)(z, offset, keys)
        return values, g

    @jax.jit
    def evaluate(z, offset, keys):
        m = simulate(exact_params, scenarios_of(space, z, offset, keys), eval_sim).metrics
        return objective_of(objective, m), m

    return value_and_grad, evaluate


# ---------------------------------------------------------------------------------------
# The search


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """restarts R, steps S (Adam iterations per restart), learning_rate (Adam's, on z),
    seed (the restarts' starts, offsets and keys; the random baseline's draws)."""

    restarts: int = 8
    steps: int = 20
    learning_rate: float = 1.0
    seed: int = 0


#: Ranges of the search's settings (flags and SearchSettings).
SETTING_RANGES = {"restarts": (1, 4096), "steps": (1, 10000), "learning_rate": (1e-4, 10.0),
                  "seed": (0, 2**31 - 1), "top": (1, 4096), "horizon": (0.5, 60.0)}


def noise_draws(rng: np.random.Generator, count: int):
    """(count, 6) sensor offsets and (count, 2) uint32 keys, as the generator draws them."""
    return rng.normal(size=(count, 6)), rng.integers(0, 2**32, size=(count, 2), dtype=np.uint32)


def ascend(value_and_grad, z0, steps: int, learning_rate: float, evaluate=None,
           progress: bool = False):
    """Gradient ascent by Adam (optax) from the rows of z0 (R, D), all rows in one call of
    ``value_and_grad(z) -> ((R,) values, (R, D) gradient)`` per step (row r's gradient is
    that of its own value). A row whose gradient is not finite is not moved that step.

    Returns (zs (S, R, D) the iterates, values (S, R) at each, [evaluate(z) for each
    iterate] (empty without ``evaluate``), count of non-finite gradient rows)."""
    import optax
    from tqdm import tqdm

    opt = optax.adam(learning_rate)
    z = jnp.asarray(z0)
    state = opt.init(z)

    @jax.jit
    def update(g, state, z):
        finite = jnp.all(jnp.isfinite(g), axis=1, keepdims=True)
        updates, state = opt.update(-jnp.where(finite, g, 0.0), state, z)  # ascent
        return optax.apply_updates(z, updates), state, jnp.sum(~finite)

    zs, values, evaluated, nonfinite = [], [], [], 0
    bar = tqdm(total=steps, disable=not progress, unit="step", desc="falsify",
               dynamic_ncols=True)
    for _ in range(steps):
        v, g = value_and_grad(z)
        if evaluate is not None:
            evaluated.append(evaluate(z))
        zs.append(np.asarray(z))
        values.append(np.asarray(v))
        z, state, bad = update(g, state, z)
        nonfinite += int(bad)
        bar.update(1)
        bar.set_postfix(best=f"{float(np.max(values)):.4g}")
    bar.close()
    return np.stack(zs), np.stack(values), evaluated, nonfinite


def falsify(space: SearchSpace, params, sim, objective: str, settings: SearchSettings,
            progress: bool = False) -> dict:
    """Gradient search and random baseline (module docstring). Returns a dict of NumPy
    arrays and numbers: ``z`` (S, R, D) iterates, ``smooth`` and ``exact`` (S, R) objective
    at each, ``metrics`` (S, R) exact-mode Metrics fields by name, ``offset`` (R, 6),
    ``keys`` (R, 2), ``random_z`` (2RS, D), ``random_values`` (2RS,), ``random_metrics``,
    ``random_offset``, ``random_keys``, ``nonfinite`` (count of gradient rows set to zero),
    ``seconds_search``, ``seconds_random`` (simulation only), ``seconds_compile``."""
    r, s = settings.restarts, settings.steps
    rng = np.random.default_rng(settings.seed)
    dtype = jnp.result_type(float)
    z = jnp.asarray(random_unconstrained(space, rng, r), dtype)
    offset, keys = noise_draws(rng, r)
    offset_j, keys_j = jnp.asarray(offset, dtype), jnp.asarray(keys)
    value_and_grad, evaluate = make_evaluators(space, params, sim, objective)
    # Compile both programs first (one call each at the first iterate, not counted), so that
    # the seconds below are simulation time, comparable between search and baseline.
    start = time.perf_counter()
    jax.block_until_ready((value_and_grad(z, offset_j, keys_j), evaluate(z, offset_j, keys_j)))
    seconds_compile = time.perf_counter() - start
    start = time.perf_counter()
    zs, smooth, evaluated, nonfinite = ascend(
        lambda z: value_and_grad(z, offset_j, keys_j), z, s, settings.learning_rate,
        evaluate=lambda z: evaluate(z, offset_j, keys_j), progress=progress)
    exact = [np.asarray(e[0]) for e in evaluated]
    metrics = [jax.tree_util.tree_map(np.asarray, e[1]) for e in evaluated]
    seconds_search = time.perf_counter() - start

    # The random baseline: as many rollouts (2 R S), R at a time (the same compiled program).
    rng_random = np.random.default_rng([settings.seed, 1])
    start = time.perf_counter()
    random_z, random_values, random_metrics, random_offset, random_keys = [], [], [], [], []
    for _ in range(2 * s):
        zr = random_unconstrained(space, rng_random, r)
        o, k = noise_draws(rng_random, r)
        vr, mr = evaluate(jnp.asarray(zr, dtype), jnp.asarray(o, dtype), jnp.asarray(k))
        random_z.append(zr)
        random_values.append(np.asarray(vr))
        random_metrics.append(jax.tree_util.tree_map(np.asarray, mr))
        random_offset.append(o)
        random_keys.append(k)
    seconds_random = time.perf_counter() - start

    def stack_metrics(ms, concat=False):
        join = np.concatenate if concat else np.stack
        return {name: join([getattr(m, name) for m in ms]) for name in METRIC_NAMES}

    return {"z": zs, "smooth": smooth, "exact": np.stack(exact),
            "metrics": stack_metrics(metrics), "offset": offset, "keys": keys,
            "random_z": np.concatenate(random_z), "random_values": np.concatenate(random_values),
            "random_metrics": stack_metrics(random_metrics, concat=True),
            "random_offset": np.concatenate(random_offset),
            "random_keys": np.concatenate(random_keys), "nonfinite": nonfinite,
            "seconds_search": seconds_search, "seconds_random": seconds_random,
            "seconds_compile": seconds_compile}


def best_so_far_curves(result: dict) -> dict:
    """Best-so-far exact-mode objective against rollouts: the gradient search's after each
    iteration (2 R rollouts per iteration, value-and-gradient and exact counted one each),
    and the random baseline's after every R draws (R rollouts each)."""
    exact = result["exact"]
    s, r = exact.shape
    grad_best = np.maximum.accumulate(exact.max(axis=1))
    random_best = np.maximum.accumulate(result["random_values"].reshape(-1, r).max(axis=1))
    return {"gradient": {"rollouts": [int(2 * r * (i + 1)) for i in range(s)],
                         "best": grad_best.tolist(),
                         "iteration_mean_smooth": result["smooth"].mean(axis=1).tolist(),
                         "iteration_max_exact": exact.max(axis=1).tolist()},
            "random": {"rollouts": [int(r * (i + 1)) for i in range(len(random_best))],
                       "best": random_best.tolist()}}


def top_scenarios(result: dict, top: int) -> list[tuple[int, int]]:
    """(iteration, restart) of the worst exact-mode iterate of each restart, for the ``top``
    worst restarts, worst first (one per restart: distinct basins)."""
    exact = result["exact"]
    best_iteration = exact.argmax(axis=0)
    best = exact[best_iteration, np.arange(exact.shape[1])]
    order = np.argsort(-best, kind="stable")[:top]
    return [(int(best_iteration[k]), int(k)) for k in order]


def _values_of(space: SearchSpace, z) -> dict:
    return {n: float(x[0]) for n, x in from_unconstrained(space, jnp.asarray(z)[None]).items()}


def _metric_dict(metrics: dict, index) -> dict:
    return {name: jsonable(np.asarray(metrics[name])[index]) for name in METRIC_NAMES}


# ---------------------------------------------------------------------------------------
# Hard sets: worst.json


HARD_SET_FORMAT = "jaxslide-hard-set"
HARD_SET_VERSION = 1
#: Physical bounds of a hard-set scenario's parameters (reading a file: beyond any search's
#: ranges, these are what the scenario model accepts).
HARD_SET_BOUNDS = {
    "nominal_speed": tuple(SCENARIOS["speed_range"][:2]),
    "impact_angle": (-math.pi / 2, math.pi / 2),
    "pedestrian_mass": (1.0, 300.0),
    "stance_jitter": (-SCENARIOS["jitter"].hi, SCENARIOS["jitter"].hi),
    "damping_jitter": (-SCENARIOS["jitter"].hi, SCENARIOS["jitter"].hi),
    "friction": tuple(SCENARIOS["friction_range"][:2]),
    "walking_speed": tuple(SCENARIOS["walking_speed_range"][:2]),
    "walking_heading": (0.0, 2.0 * math.pi),
    "step_speed": tuple(SCENARIOS["adversarial_step_speed"][:2]),
    "step_delay": (-5.0, 5.0),
}
#: Bounds of the scalars of a hard set's scenario (attractor_distance [m], approach_time [s]).
HARD_SET_SCALARS = {"attractor_distance": tuple(SCENARIOS["attractor_distance"][:2]),
                    "approach_time": tuple(SCENARIOS["approach_time"][:2])}


def hard_set_entry(space: SearchSpace, parameters: dict, offset, keys, objective: str,
                   value: float) -> dict:
    """One scenario of a hard set: the space's discrete choices and scalars, every
    parameter's value (``parameters``: name → float), the sensor offset (6,) and noise key
    (2,), and the objective it scored."""
    return {"behaviour": space.behaviour, "pedestrian": space.pedestrian,
            "bystanders": space.bystanders, "attractor_distance": space.attractor_distance,
            "approach_time": space.approach_time,
            "parameters": {n: float(v) for n, v in parameters.items()},
            "sensor_offset": [float(x) for x in offset], "key": [int(k) for k in keys],
            "objective": {"name": objective, "value": float(value)}}


def write_hard_set(path, entries: list[dict]) -> None:
    """Write ``entries`` (:func:`hard_set_entry`) as a hard-set file (atomically)."""
    write_text_atomic(path, json.dumps({"format": HARD_SET_FORMAT, "version": HARD_SET_VERSION,
                                        "scenarios": entries}, indent=1) + "\n")


def _entry_space(entry: dict) -> SearchSpace:
    """The SearchSpace that places one checked hard-set entry (all its parameters fixed)."""
    names = tuple(entry["parameters"])
    return SearchSpace(behaviour=entry["behaviour"], pedestrian=entry["pedestrian"],
                       bystanders=entry["bystanders"], names=(), lo=(), hi=(),
                       fixed=tuple((n, float(entry["parameters"][n])) for n in names),
                       attractor_distance=float(entry["attractor_distance"]),
                       approach_time=float(entry["approach_time"]))


def _number(where: str, name: str, value, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: {name} = {value!r}: expected a finite number")
    if not lo <= value <= hi:
        raise ConfigError(f"{where}: {name} = {value!r} is outside [{lo:g}, {hi:g}]")
    return float(value)


def read_hard_set(path) -> tuple[dict, ...]:
    """The checked scenarios of a hard-set file (``worst.json`` of ``jaxslide falsify``);
    every error names the file, the scenario and the field."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: hard-set file not found") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise ConfigError(f"{path}: not a readable hard-set JSON file ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != HARD_SET_FORMAT:
        raise ConfigError(f"{path}: not a hard-set file (expected format = "
                          f"{HARD_SET_FORMAT!r}: worst.json of jaxslide falsify)")
    if doc.get("version") != HARD_SET_VERSION:
        raise ConfigError(f"{path}: hard-set version {doc.get('version')!r}; this jaxslide "
                          f"reads version {HARD_SET_VERSION}")
    entries = doc.get("scenarios")
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f"{path}: scenarios: expected a non-empty list")
    out = []
    for i, e in enumerate(entries):
        where = f"{path}: scenarios[{i}]"
        if not isinstance(e, dict):
            raise ConfigError(f"{where}: expected an object")
        if e.get("behaviour") not in BEHAVIOURS:
            raise ConfigError(f"{where}: behaviour = {e.get('behaviour')!r} is not one of "
                              f"{list(BEHAVIOURS)}")
        if e.get("pedestrian") not in PEDESTRIAN_TYPES:
            raise ConfigError(f"{where}: pedestrian = {e.get('pedestrian')!r} is not one of "
                              f"{list(PEDESTRIAN_TYPES)}")
        b = e.get("bystanders")
        if isinstance(b, bool) or not isinstance(b, int) or not 0 <= b <= SCENARIOS["bystanders"].hi:
            raise ConfigError(f"{where}: bystanders = {b!r}: expected an integer in "
                              f"[0, {SCENARIOS['bystanders'].hi:g}]")
        scalars = {k: _number(where, k, e.get(k), *r) for k, r in HARD_SET_SCALARS.items()}
        params = e.get("parameters")
        if not isinstance(params, dict):
            raise ConfigError(f"{where}: parameters: expected an object")
        bounds = {n: HARD_SET_BOUNDS[n] for n, (_, applies, _) in PARAMETERS.items()
                  if applies == "all" or e["behaviour"] in applies}
        bounds.update({n: (-1.0, 1.0) for n in bystander_names(b)})
        missing, unknown = sorted(set(bounds) - set(params)), sorted(set(params) - set(bounds))
        if missing or unknown:
            raise ConfigError(f"{where}: parameters: missing {missing}, unknown {unknown} "
                              f"(a {e['behaviour']} scenario with {b} bystanders has "
                              f"{sorted(bounds)})")
        values = {n: _number(where, f"parameters.{n}", params[n], *bounds[n]) for n in bounds}
        offset, key = e.get("sensor_offset"), e.get("key")
        if (not isinstance(offset, list) or len(offset) != 6
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                           and math.isfinite(x) for x in offset)):
            raise ConfigError(f"{where}: sensor_offset: expected 6 finite numbers")
        if (not isinstance(key, list) or len(key) != 2
                or not all(isinstance(k, int) and not isinstance(k, bool) and 0 <= k < 2**32
                           for k in key)):
            raise ConfigError(f"{where}: key: expected 2 integers in [0, 2^32)")
        out.append({"behaviour": e["behaviour"], "pedestrian": e["pedestrian"], "bystanders": b,
                    **scalars, "parameters": values, "sensor_offset": [float(x) for x in offset],
                    "key": list(key)})
    counts = {1 + x["bystanders"] for x in out}
    if len(counts) > 1:
        raise ConfigError(f"{path}: the scenarios have different numbers of pedestrians "
                          f"({sorted(counts)}); a batch has one")
    return tuple(out)


def hard_set_scenarios(entries) -> Scenarios:
    """The :class:`Scenarios` batch (K,) of checked hard-set entries (:func:`read_hard_set`),
    placed by :func:`place`."""
    batches = []
    for e in entries:
        space = _entry_space(e)
        values = {n: jnp.asarray([v]) for n, v in e["parameters"].items()}
        batches.append(place(space, values, np.asarray([e["sensor_offset"]]),
                             np.asarray([e["key"]], np.uint32)))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *batches)


# ---------------------------------------------------------------------------------------
# The report, the plots and the command


def search_report(space: SearchSpace, objective: str, settings: SearchSettings, result: dict,
                  top: int) -> dict:
    """The JSON-ready record of a search (falsify.json without config and versions): the
    ranges, the top-K scenarios found (parameters and exact-mode metrics), the random
    baseline's worst, the ratio, rollouts, seconds, curves."""
    s, r = result["exact"].shape
    found = []
    for it, k in top_scenarios(result, top):
        found.append({"restart": k, "iteration": it,
                      "objective": float(result["exact"][it, k]),
                      "objective_smooth": float(result["smooth"][it, k]),
                      "parameters": _values_of(space, result["z"][it, k]),
                      "sensor_offset": result["offset"][k].tolist(),
                      "key": result["keys"][k].tolist(),
                      "metrics": _metric_dict(result["metrics"], (it, k))})
    j = int(np.argmax(result["random_values"]))
    random_worst = {"draw": j, "objective": float(result["random_values"][j]),
                    "parameters": _values_of(space, result["random_z"][j]),
                    "metrics": _metric_dict(result["random_metrics"], j)}
    first = result["exact"][0]  # the restarts' uniform starts: R random scenarios
    worst_gradient, worst_random = found[0]["objective"], random_worst["objective"]
    return {
        "objective": objective, "unit": OBJECTIVE_UNITS[objective],
        "behaviour": space.behaviour, "pedestrian": space.pedestrian,
        "bystanders": space.bystanders,
        "ranges": {n: list(v) for n, v in space.ranges().items()},
        "searched": list(space.names),
        "settings": dataclasses.asdict(settings), "top": top,
        "worst_gradient": worst_gradient, "worst_random": worst_random,
        "ratio": worst_gradient / worst_random if worst_random > 0 else None,
        "worst_of_starts": float(first.max()),
        "rollouts": {"gradient_value_and_grad": r * s, "gradient_exact": r * s,
                     "gradient_total": 2 * r * s, "random": int(result["random_values"].size),
                     "counting": "one value-and-gradient rollout of one scenario counts one, "
                                 "its exact-mode re-evaluation one more"},
        "seconds": {"search": result["seconds_search"], "random": result["seconds_random"],
                    "compile": result["seconds_compile"]},
        "nonfinite_gradients": int(result["nonfinite"]),
        "found": found, "random_worst": random_worst,
        "curves": best_so_far_curves(result),
    }


def record_top(space: SearchSpace, params, sim, report: dict):
    """The top scenarios re-simulated in exact mode with the trajectory recorded: (Scenarios,
    Trajectory as NumPy (K, T, ...))."""
    from jaxslide.simulate import simulate

    values = {n: jnp.asarray([f["parameters"][n] for f in report["found"]])
              for n in space.ranges()}
    offset = np.asarray([f["sensor_offset"] for f in report["found"]])
    keys = np.asarray([f["key"] for f in report["found"]], np.uint32)
    scenarios = place(space, values, offset, keys)
    rec = dataclasses.replace(sim, record=True, remat=False)
    result = simulate(mode_params(params, "exact"), scenarios, rec)
    return scenarios, jax.tree_util.tree_map(np.asarray, result.trajectory)


def plot_scenario(path: Path, trajectory, scenarios, index: int, entry: dict, objective: str,
                  force_limit: float) -> None:
    """Force against time and the top view of the paths of one found scenario."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = trajectory.time[index]
    force = trajectory.ped_force[index]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for p in range(force.shape[1]):
        a.plot(t, force[:, p], label="pedestrian 0" if p == 0 else f"bystander {p}")
    a.axhline(force_limit, color="k", ls=":", lw=1, label=f"F_n = {force_limit:g} N")
    a.axhline(ISO_LOWER_LEG_QUASI_STATIC_LIMIT, color="tab:orange", ls="--", lw=1,
              label="ISO quasi-static 130 N")
    a.axhline(ISO_LOWER_LEG_TRANSIENT_LIMIT, color="tab:red", ls="--", lw=1,
              label="ISO transient 260 N")
    a.set_xlabel("t [s]")
    a.set_ylabel("normal contact force [N]")
    a.legend(fontsize=7)
    pose = trajectory.pose[index]
    b.plot(pose[:, 0], pose[:, 1], color="tab:blue", label="robot")
    peds = trajectory.ped_position[index]
    radius = np.asarray(scenarios.ped_radius[index])
    k = int(np.argmax(force.max(axis=1)))
    for p in range(peds.shape[1]):
        b.plot(peds[:, p, 0], peds[:, p, 1], color="tab:green" if p == 0 else "tab:gray")
        b.add_patch(plt.Circle(peds[k, p], radius[p], fill=False,
                               color="tab:green" if p == 0 else "tab:gray"))
    heading = np.array([np.cos(pose[k, 2]), np.sin(pose[k, 2])])
    b.add_patch(plt.Circle(pose[k, :2] + QOLO_BUMPER_OFFSET * heading, QOLO_BUMPER_RADIUS,
                           fill=False, color="tab:blue", ls="--", label="bumper at the peak"))
    b.plot(*np.asarray(scenarios.attractor[index]), "k*", label="attractor")
    b.set_aspect("equal")
    b.set_xlabel("x [m]")
    b.set_ylabel("y [m]")
    b.set_title(f"at the peak, t = {t[k]:.2f} s", fontsize=9)
    b.legend(fontsize=7)
    pars = entry["parameters"]
    fig.suptitle(f"{objective} = {entry['objective']:.4g} {OBJECTIVE_UNITS[objective]}: "
                 f"v = {pars['nominal_speed']:.2f} m/s, γ₀ = {pars['impact_angle']:.2f} rad, "
                 f"m = {pars['pedestrian_mass']:.0f} kg", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_curves(path: Path, report: dict) -> None:
    """Best-so-far exact-mode objective against rollouts, gradient search and random."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = report["curves"]
    fig, ax = plt.subplots(figsize=(6.5, 4))
    ax.plot(c["gradient"]["rollouts"], c["gradient"]["best"], "o-", ms=3,
            label="gradient search (best so far)")
    ax.plot(c["gradient"]["rollouts"], c["gradient"]["iteration_max_exact"], ".", ms=3,
            color="tab:blue", alpha=0.4, label="gradient: worst of the iteration")
    ax.plot(c["random"]["rollouts"], c["random"]["best"], "s-", ms=3,
            label="random (best so far)")
    ax.set_xlabel("rollouts")
    ax.set_ylabel(f"{report['objective']} [{report['unit']}] (exact mode)")
    ax.set_title(f"{report['behaviour']} {report['pedestrian']}: worst found "
                 f"{report['worst_gradient']:.4g} vs random {report['worst_random']:.4g}",
                 fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _check_int(flag: str, value: int, lo: int, hi: int) -> int:
    if not lo <= value <= hi:
        raise ConfigError(f"{flag} {value}: outside the allowed range [{lo}, {hi}]")
    return value


def _check_float(flag: str, value: float, lo: float, hi: float) -> float:
    if not (math.isfinite(value) and lo <= value <= hi):
        raise ConfigError(f"{flag} {value:g}: outside the allowed range [{lo:g}, {hi:g}]")
    return value


def check_args(args) -> None:
    """Every numeric flag in its range (:data:`SETTING_RANGES`), before any work."""
    _check_int("--restarts", args.restarts, *SETTING_RANGES["restarts"])
    _check_int("--steps", args.steps, *SETTING_RANGES["steps"])
    _check_int("--seed", args.seed, *SETTING_RANGES["seed"])
    _check_int("--top", args.top, *SETTING_RANGES["top"])
    if args.top > args.restarts:
        raise ConfigError(f"--top {args.top}: at most --restarts ({args.restarts}): one "
                          f"scenario per restart (allowed: [1, {args.restarts}])")
    _check_float("--horizon", args.horizon, *SETTING_RANGES["horizon"])
    _check_float("--learning-rate", args.learning_rate, *SETTING_RANGES["learning_rate"])


def load_inputs(args):
    """(RunConfig with --horizon and the gains of --gains, SearchSpace), checked: the config
    file, the gains file, the objective against the config, the behaviour and pedestrian
    among the config's."""
    from jaxslide.config import load_run_config
    from jaxslide.control.sliding_ds import SlidingDSGains
    from jaxslide.export import read_gains

    run = load_run_config(args.config)
    sc = run.scenarios
    if args.behaviour not in sc.behaviours:
        raise ConfigError(f"--behaviour {args.behaviour}: not among the config's "
                          f"scenarios.behaviours {list(sc.behaviours)}")
    if args.pedestrian not in sc.pedestrian_types:
        raise ConfigError(f"--pedestrian {args.pedestrian}: not among the config's "
                          f"scenarios.pedestrian_types {list(sc.pedestrian_types)}")
    check_objective(args.objective, sc.bystanders)
    if run.params.controller.kind != "sliding_ds":
        raise ConfigError(f"{args.config}: controller.kind = {run.params.controller.kind!r}: "
                          f"falsify tests the sliding_ds gains (allowed: 'sliding_ds')")
    gains = SlidingDSGains() if args.gains == "paper" else read_gains(Path(args.gains))
    space = search_space(sc, args.behaviour, args.pedestrian)
    ctrl = run.params.controller.replace(sliding=gains)
    run = dataclasses.replace(run, params=run.params.replace(controller=ctrl),
                              sim=dataclasses.replace(run.sim, horizon=args.horizon))
    return run, space


def versions() -> dict:
    """Library versions, the jaxslide version and its git commit."""
    from jaxslide.cli import version
    from jaxslide.export import git_commit
    from jaxslide.tune.sensitivity.study import versions as library_versions

    return {**library_versions(), "jaxslide": version(),
            "commit": git_commit(Path(__file__).parent), "device": jax.devices()[0].device_kind,
            "device_count": jax.device_count()}


def run_falsify(args, log=print) -> dict:
    """``jaxslide falsify``: check, search, write DIR (module docstring)."""
    check_args(args)
    run, space = load_inputs(args)
    out = Path(args.out)
    settings = SearchSettings(restarts=args.restarts, steps=args.steps,
                              learning_rate=args.learning_rate, seed=args.seed)
    log(f"falsify {args.objective}: {space.behaviour} {space.pedestrian}, {space.dim} "
        f"parameters, {settings.restarts} restarts x {settings.steps} steps, "
        f"{args.horizon:g} s horizon; random baseline of {2 * settings.restarts * settings.steps}")
    result = falsify(space, run.params, run.sim, args.objective, settings,
                     progress=not args.no_progress)
    report = search_report(space, args.objective, settings, result, args.top)
    report["config"] = {"file": str(args.config), "scenarios": dataclasses.asdict(run.scenarios),
                        "horizon": args.horizon, "gains": args.gains,
                        "gains_values": {n: float(getattr(run.params.controller.sliding, n))
                                         for n in ("virtual_mass", "tangential_damping",
                                                   "normal_damping", "force_limit",
                                                   "activation_force", "max_contact_speed",
                                                   "release_force")}}
    report["versions"] = versions()
    out.mkdir(parents=True, exist_ok=True)
    entries = [hard_set_entry(space, f["parameters"], f["sensor_offset"], f["key"],
                              args.objective, f["objective"]) for f in report["found"]]
    write_hard_set(out / "worst.json", entries)
    scenarios, trajectory = record_top(space, run.params, run.sim, report)
    plots = []
    for i, f in enumerate(report["found"]):
        path = out / f"worst_{i}.png"
        plot_scenario(path, trajectory, scenarios, i, f, args.objective,
                      float(run.params.controller.sliding.force_limit))
        plots.append(path.name)
    plot_curves(out / "curves.png", report)
    report["plots"] = plots + ["curves.png"]
    write_text_atomic(out / "falsify.json", json.dumps(report, indent=1) + "\n")
    ratio = report["ratio"]
    log(f"worst {args.objective}: gradient {report['worst_gradient']:.4g} "
        f"{report['unit']} vs random {report['worst_random']:.4g} {report['unit']}"
        + (f" (ratio {ratio:.3f})" if ratio is not None else "")
        + f", {report['rollouts']['gradient_total']} rollouts each; "
        f"{report['seconds']['search']:.1f} s search, {report['seconds']['random']:.1f} s random")
    return report


def _falsify_command(args) -> int:
    report = run_falsify(args)
    out = Path(args.out)
    for name in ["falsify.json", "worst.json"] + report["plots"]:
        print(f"wrote {out / name}")
    return 0


def add_parser(sub) -> argparse.ArgumentParser:
    """``falsify --gains FILE|paper --config FILE --out DIR [...]``."""
    p = sub.add_parser(
        "falsify", help="search the worst collision of a gain set by gradient ascent",
        description="Gradient ascent (Adam, random restarts, smooth-mode gradients, exact-mode "
                    "scores) on the collision scenario's parameters inside their ranges, "
                    "against the worst of as many random scenarios; writes DIR/falsify.json, "
                    "DIR/worst.json (a hard set for jaxslide tune --hard-set), a plot per "
                    "found scenario and curves.png.")
    p.add_argument("--gains", required=True,
                   help="a tuning run's gains.json, or 'paper' (the paper's gains)")
    p.add_argument("--config", default="configs/default.toml",
                   help="run config of the collision family (default configs/default.toml)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--objective", choices=OBJECTIVES, default="peak_force",
                   help="what to maximise (default peak_force)")
    p.add_argument("--behaviour", choices=BEHAVIOURS, default="static",
                   help="the pedestrian's behaviour, fixed for the search (default static)")
    p.add_argument("--pedestrian", choices=PEDESTRIAN_TYPES, default="adult",
                   help="the pedestrian type (default adult)")
    p.add_argument("--restarts", type=int, default=SearchSettings.restarts,
                   help=f"random restarts R (default {SearchSettings.restarts})")
    p.add_argument("--steps", type=int, default=SearchSettings.steps,
                   help=f"Adam steps per restart S (default {SearchSettings.steps})")
    p.add_argument("--learning-rate", type=float, default=SearchSettings.learning_rate,
                   help=f"Adam's step on z (default {SearchSettings.learning_rate})")
    p.add_argument("--horizon", type=float, default=4.0,
                   help="simulated time per rollout [s] (default 4)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--top", type=int, default=3,
                   help="scenarios kept, plotted and written to worst.json (default 3)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_falsify_command)
    return p
