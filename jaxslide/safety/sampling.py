"""Scenario chunks for ``jaxslide safety``: plain draws from the config's distribution p, or
importance sampling from a defensive mixture concentrated on the dangerous corner.

Chunk c of a run with seed s holds the scenarios of ``ScenarioConfig(seed=chunk_seed(s, c),
count=size)``: scenario i of chunk c is the same whatever the number of chunks, so a run of
N scenarios is the first N of a longer one and a resumed run continues the same stream.

Importance sampling (collision family only). Exceedances of the transient limit concentrate
at high speed, near-central impacts (γ₀ ≈ 0) and pedestrians who step in late; uniform
sampling spends most rollouts elsewhere. :class:`Proposal` draws the nominal speed v, the
design impact angle γ₀ and the behaviour b from q = α p + (1 - α) q' (every other draw, the
pedestrian type, walking velocity, friction, sensor offset, noise key, stays p's), with

- speed: q'(v) ∝ p(v) exp(β u), u = (v - v_lo) / (v_hi - v_lo) ∈ [0, 1] (a tilt towards the
  fastest speed of the config's list, or a truncated exponential on ``speed_range``);
- angle: q'(γ₀) the normal N(γ_c, σ²) truncated to ``impact_angle_range``, γ_c = 0 clipped
  into the range;
- behaviour: q'(adversarial) = a, the other behaviours in p's proportions.

The weight of a scenario is w = p(x) / q(x) = 1 / (α + (1 - α) r(x)), r = q'/p the product
of the three factors' ratios; w ≤ 1/α (the defensive part keeps the bulk of p covered:
Hesterberg, Technometrics 37, 1995) and E_q[w] = 1. The weights go to
:class:`jaxslide.safety.stats.SafetyChunk`, whose self-normalised estimates are consistent
for every p-probability, the rare corner's included.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import stats as sps

from jaxslide.model.scenarios import (BEHAVIOURS, ScenarioConfig, Scenarios, build_scenarios,
                                      collision_draws, generate_scenarios)
from jaxslide.validate import ConfigError

#: Allowed ranges of the Proposal fields (inclusive; angle_width > 0, defensive > 0).
PROPOSAL_RANGES = {"defensive": (0.0, 1.0), "speed_tilt": (0.0, 20.0),
                   "angle_width": (0.0, 10.0), "adversarial": (0.0, 1.0)}


@dataclasses.dataclass(frozen=True)
class Proposal:
    """The importance-sampling proposal (module doc).

    defensive: α ∈ (0, 1], the share of draws from p itself (weights ≤ 1/α);
    speed_tilt: β ∈ [0, 20], the exponential tilt of the speed towards the fastest [-];
    angle_width: σ ∈ (0, 10], the width of the impact angle's normal about γ₀ = 0 [rad];
    adversarial: a ∈ [0, 1], q''s probability of the adversarial behaviour.
    """

    defensive: float = 0.3
    speed_tilt: float = 4.0
    angle_width: float = 0.25
    adversarial: float = 0.6

    def __post_init__(self):
        for name, (lo, hi) in PROPOSAL_RANGES.items():
            value = getattr(self, name)
            open_low = name in ("defensive", "angle_width")
            bad = (isinstance(value, bool) or not isinstance(value, (int, float))
                   or not math.isfinite(value) or value > hi
                   or (value <= lo if open_low else value < lo))
            if bad:
                bracket = "(" if open_low else "["
                raise ConfigError(f"proposal.{name} = {value!r} is outside the allowed range "
                                  f"{bracket}{lo:g}, {hi:g}]")


def chunk_seed(seed: int, chunk: int) -> int:
    """The scenario seed of chunk ``chunk`` of a run seeded ``seed`` (independent streams)."""
    return int(np.random.SeedSequence([seed, chunk]).generate_state(1)[0] >> 1)  # < 2³¹


def check_proposal_config(config: ScenarioConfig) -> None:
    """Importance sampling re-draws speed, angle and behaviour of the collision family."""
    if config.family != "collision":
        raise ConfigError(f"scenarios.family = {config.family!r}: importance sampling "
                          f"(--importance) draws the collision family only (allowed: "
                          f"'collision', or plain sampling)")


def _unit(v, lo, hi):
    return np.zeros_like(v) if hi <= lo else (v - lo) / (hi - lo)


def _speed_levels(config: ScenarioConfig, beta: float):
    """(values, q', z) of a discrete speed list, p uniform over its entries: q'(v) = p exp(β u)
    / z with z = Σ p exp(β u); None for a speed range of non-zero width. A range of zero
    width is one level (q' = p)."""
    if config.speed_range is not None:
        lo, hi = config.speed_range
        if hi > lo:
            return None
        values = np.array([lo], float)
    else:
        values = np.asarray(config.speeds, float)
    p = 1.0 / values.size
    tilt = np.exp(beta * _unit(values, values.min(), values.max()))
    z = float(np.sum(p * tilt))
    return values, p * tilt / z, z


def _speed_ratio(config: ScenarioConfig, beta: float, speed) -> np.ndarray:
    """q'(v) / p(v) of the speed factor."""
    levels = _speed_levels(config, beta)
    if levels is None:
        u = _unit(speed, *config.speed_range)
        return np.ones_like(u) if beta == 0 else beta * np.exp(beta * u) / math.expm1(beta)
    values, _, z = levels
    return np.exp(beta * _unit(speed, values.min(), values.max())) / z


def _draw_speed(rng, config: ScenarioConfig, beta: float, n: int) -> np.ndarray:
    levels = _speed_levels(config, beta)
    if levels is None:
        lo, hi = config.speed_range
        x = rng.random(n)
        u = x if beta == 0 else np.log1p(x * math.expm1(beta)) / beta
        return lo + (hi - lo) * u
    values, q, _ = levels
    return rng.choice(values, size=n, p=q)


def _angle_law(config: ScenarioConfig, width: float):
    lo, hi = config.impact_angle_range
    centre = min(max(0.0, lo), hi)
    return sps.truncnorm((lo - centre) / width, (hi - centre) / width, loc=centre, scale=width)


def _angle_ratio(config: ScenarioConfig, width: float, angle) -> np.ndarray:
    lo, hi = config.impact_angle_range
    if hi <= lo:
        return np.ones_like(angle)
    return _angle_law(config, width).pdf(angle) * (hi - lo)


def _behaviour_laws(config: ScenarioConfig, adversarial: float):
    """(codes, p, q') of the behaviour factor, over the config's behaviours."""
    codes = np.array([BEHAVIOURS.index(b) for b in config.behaviours])
    p = np.asarray(config.behaviour_weights, float)
    p = p / p.sum()
    is_adv = codes == BEHAVIOURS.index("adversarial")
    p_adv = float(p[is_adv].sum())
    if not is_adv.any() or p_adv >= 1.0:
        return codes, p, p
    q = np.where(is_adv, adversarial, p * (1.0 - adversarial) / (1.0 - p_adv))
    return codes, p, q


def _behaviour_ratio(config: ScenarioConfig, adversarial: float, behaviour) -> np.ndarray:
    codes, p, q = _behaviour_laws(config, adversarial)
    ratio = np.zeros(len(BEHAVIOURS))
    ratio[codes] = np.divide(q, p, out=np.full(p.shape, np.inf), where=p > 0)
    return ratio[np.asarray(behaviour, int)]


def density_ratio(config: ScenarioConfig, proposal: Proposal, speed, angle, behaviour):
    """r(x) = q'(x) / p(x) over (v, γ₀, b): (N,) arrays → (N,) ratios."""
    return (_speed_ratio(config, proposal.speed_tilt, np.asarray(speed, float))
            * _angle_ratio(config, proposal.angle_width, np.asarray(angle, float))
            * _behaviour_ratio(config, proposal.adversarial, behaviour))


def importance_conditions(rng, config: ScenarioConfig, proposal: Proposal, speed, angle,
                          behaviour):
    """Turn p-draws of (v, γ₀, b) (each (N,)) into q-draws and their weights.

    A share α keeps its p-draw (the defensive component); the rest is drawn from q' with
    ``rng``. Returns (speed, angle, behaviour, weight), each (N,); weight = p / q."""
    n = np.shape(speed)[0]
    from_q = rng.random(n) >= proposal.defensive
    m = int(from_q.sum())
    speed, angle, behaviour = (np.array(a) for a in (speed, angle, behaviour))
    speed[from_q] = _draw_speed(rng, config, proposal.speed_tilt, m)
    angle[from_q] = _angle_law(config, proposal.angle_width).rvs(size=m, random_state=rng)
    codes, _, q = _behaviour_laws(config, proposal.adversarial)
    behaviour[from_q] = rng.choice(codes, size=m, p=q / q.sum())
    r = density_ratio(config, proposal, speed, angle, behaviour)
    alpha = proposal.defensive
    weight = 1.0 / (alpha + (1.0 - alpha) * r)
    return speed, angle, behaviour, weight


def draw_chunk(config: ScenarioConfig, chunk: int, size: int,
               proposal: Proposal | None = None) -> tuple[Scenarios, np.ndarray | None]:
    """Chunk ``chunk`` of ``size`` scenarios (module doc) and its importance weights (None
    for plain sampling)."""
    chunk_config = dataclasses.replace(config, count=size, seed=chunk_seed(config.seed, chunk))
    if proposal is None:
        return generate_scenarios(chunk_config), None
    check_proposal_config(config)
    draws = collision_draws(chunk_config)
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, chunk, 1]))
    draws["speed"], draws["angle"], draws["behaviour"], weight = importance_conditions(
        rng, config, proposal, draws["speed"], draws["angle"], draws["behaviour"])
    return build_scenarios(**draws), weight
