"""Modulated DS obstacle avoidance (SPEC §5; Huber, Billard and Slotine 2019, the planner of
the paper's integrated experiment, Fig. MDS_SDS): the linear DS towards the attractor,
modulated around K moving convex obstacles, tracked by a point ahead of the axle.

Per obstacle k, at the tracked point ξ (all in W):

    Γ_k(ξ)     = ‖ξ − c_k‖ / R_k(ξ)   the radial distance function of Huber et al. 2019
                 (R_k: the boundary's distance from the centre c_k along the ray through ξ),
                 Γ = 1 on the boundary, > 1 outside, ∈ [0, 1) inside. For an ellipse of
                 semi-axes (A, B) about its centre it is √((x/A)² + (y/B)²) in the ellipse's
                 frame: the p = 1 case of the ((x/A)^2p + (y/B)^2p)^(1/2p) form of
                 Khansari-Zadeh and Billard 2012, homogeneous of degree 1 along each ray.
    E_k        = [r_k, t_k]: r_k the reference direction (ξ − c_k)/‖ξ − c_k‖, t_k ⊥ n_k with
                 n_k = ∇Γ_k/‖∇Γ_k‖ the normal. det E = ⟨r, n⟩ > 0 for a star-shaped
                 obstacle about its centre, so E is invertible also where r ≠ n (ellipses).
    D_k        = diag(1 − δ_k, 1 + δ_k),  δ_k = w_k / Γ_k^(1/ρ)  (ρ: reactivity; ρ = 1 gives
                 the eigenvalues 1 − 1/Γ normal and 1 + 1/Γ tangent of SPEC §5)
    ξ̇_k        = u_k + E_k D_k E_k⁻¹ (f(ξ) − u_k),  u_k = w_k η_k ξ̇_obs,k

with f the linear DS (:func:`jaxslide.control.linear_ds.linear_ds_velocity`), ξ̇_obs,k the
obstacle's velocity (the modulation acts on the velocity relative to the obstacle, then the
obstacle's velocity is added back, faded by η_k = min(1, Γ_k^(−1/ρ)) so that a distant
walker does not drag the robot along), and w_k = v_k χ_k the obstacle's presence: v_k the
visibility (``ped_visible``; an invisible pedestrian has D = I, u = 0 and weight 0, without
being indexed away) and χ_k a C¹ cutoff that goes from 1 to 0 as the radial surface
distance s_k = (Γ_k − 1) R_k grows from ``cutoff_distance``/2 to ``cutoff_distance``.

The obstacles combine as ξ̇ = f + Σ_k ω_k (ξ̇_k − f) with ω_k = w_k/d_k / Σ_j w_j/d_j,
d_k = ε softplus((Γ_k − 1)/ε) (ε = :data:`GAMMA_WIDTH`): the weights sum to one over the
present obstacles (for two it is Khansari-Zadeh and Billard's ω_1 = (Γ_2 − 1)/((Γ_1 − 1) +
(Γ_2 − 1))) and the closest one dominates as its Γ → 1; with none present, ξ̇ = f. The
speed is limited in the obstacles' frame: ξ̇ ← ū + (ξ̇ − ū) · ξ_max / max(|ξ̇ − ū|, ξ_max),
ū = Σ_k ω_k u_k, ξ_max = ``max_speed``; then
:func:`~jaxslide.control.planner.unicycle_command` for the tracked point.

Differences from Huber et al. 2019, and why:

- The modulated velocities are averaged linearly, not by Huber's directional (κ-space)
  weighted mean: that mean has a branch cut where a modulated velocity opposes f and is
  undefined where one vanishes (the stagnation point, the attractor, the inside after
  contact), all reached here, whereas a planner inside a differentiated rollout must be
  smooth. The two agree for one obstacle and near any boundary (where ω → 1).
- Inside an obstacle (Γ < 1, reachable after a contact or when a walker closes in faster
  than the robot can evade), δ = 1 + tanh((1 − Γ)/ρ) ∈ [1, 2): C¹ with Γ^(−1/ρ) at Γ = 1,
  bounded (no division by Γ − 1 anywhere), so an approaching velocity is reflected outwards
  (normal eigenvalue ∈ (−1, 0]) and the field stays finite.
- The speed limit acts on the velocity relative to ū, not on ξ̇ itself: scaling the
  relative velocity by a positive factor keeps the sign of its normal component, so the
  limit cannot push the robot into a pedestrian who walks at it (limiting ξ̇ itself, with
  the obstacle's velocity u = ξ̇_obs on the boundary, would). |ξ̇| may thus exceed
  ``max_speed`` by |ū|, the faded velocity of the nearby pedestrians (0 with none near or
  all standing); Qolo's speed limits apply downstream. Static obstacles: |ξ̇| ≤ max_speed.
- Tail effect (Khansari-Zadeh and Billard 2012, §III-C): by default (``tail_effect=False``)
  only the approaching normal component (⟨ξ̇ − u, n⟩ < 0) is scaled by 1 − δ; a receding one
  is left alone, so the robot is not held back once past an obstacle (and, inside, a velocity
  that already points out is not turned in). ``tail_effect=True`` applies E D E⁻¹ to either
  sign outside (and stops the receding component inside rather than reversing it).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslide.control import smooth
from jaxslide.control.linear_ds import LOOKAHEAD, LinearDS, linear_ds_velocity
from jaxslide.control.planner import (Planner, PlannerView, TunableParam, look_ahead_point,
                                     unicycle_command)
from jaxslide.geometry import QOLO_BUMPER_RADIUS
from jaxslide.pytree import pytree_dataclass, static_field
from jaxslide.ranges import Range
from jaxslide.validate import ConfigError, check_number

#: Width ε of the softplus that keeps the weight distance d = ε softplus((Γ − 1)/ε) positive
#: inside an obstacle [-] (in units of Γ). At a boundary (d = ε ln 2) another obstacle at Γ_j
#: keeps a weight of about ε ln 2 / (Γ_j − 1) of the closest one's: 1.4 % at Γ_j = 1.5.
GAMMA_WIDTH = 1e-2
#: Presence w = v χ below which an obstacle is left out of the weights [-].
PRESENCE_FLOOR = 1e-30
#: Squared length below which a direction is undefined and e_x is used [m²] (the tracked
#: point at an obstacle's very centre: 0.45 m into a pedestrian, not reachable).
DIRECTION_EPS = 1e-12

#: Allowed range of each :class:`ModulatedDS` field, checked on concrete values.
RANGES = {
    "gain": Range(1e-3, 10.0),  # [1/s]
    "lookahead": Range(0.05, 1.0),  # [m]
    "safety_margin": Range(0.0, 1.0),  # [m]
    "reactivity": Range(0.1, 10.0),  # [-]
    "clearance": Range(0.0, 1.5),  # [m]
    "cutoff_distance": Range(0.1, 50.0),  # [m]
}


@pytree_dataclass
class ModulatedDS:
    """Parameters of the modulated-DS planner (all leaves tunable except ``tail_effect``).

    gain: () K of the nominal linear DS ẋ = −K (x − x*) [1/s], in [1e-3, 10]
    lookahead: () distance of the tracked point ahead of the axle [m], in [0.05, 1]
    safety_margin: () added to every pedestrian's obstacle radius [m], in [0, 1]
    reactivity: () ρ of δ = 1/Γ^(1/ρ) [-], in [0.1, 10]; larger: the modulation reaches
        further out and turns the robot away earlier
    clearance: () the robot's radius about the tracked point [m], in [0, 1.5]; a pedestrian
        of radius r_p is the circle r_p + clearance + safety_margin about its centre. The
        default is the bumper radius r_b = 0.33 (SPEC §1): contacts happen on the bumper
        circle (centre l = 0.2425 ahead of the axle), whose centre lies lookahead − l =
        0.0575 m behind the tracked point at the default lookahead; the default margin
        (0.1 m) covers that offset, so the tracked point outside the obstacle keeps the
        bumper circle at least 0.0425 m off the leg.
    cutoff_distance: () radial surface distance beyond which an obstacle is ignored [m], in
        [0.1, 50]; its presence fades (C¹) from half that distance
    tail_effect: static; modulate also the receding normal component (see the module)
    """

    gain: float = 1.0
    lookahead: float = LOOKAHEAD
    safety_margin: float = 0.1
    reactivity: float = 1.0
    clearance: float = QOLO_BUMPER_RADIUS
    cutoff_distance: float = 3.0
    tail_effect: bool = static_field(False)

    def __post_init__(self):
        check_params(self)


def check_params(params: ModulatedDS) -> None:
    """Raise :class:`~jaxslide.validate.ConfigError` naming the field, its value and its
    range for a field out of :data:`RANGES`. Fields that are not plain numbers (arrays,
    tracers: a pytree rebuilt inside jit, vmap or grad) are not checked."""
    for name, allowed in RANGES.items():
        value = getattr(params, name)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            check_number("planner.modulated_ds", name, value, *allowed)
    if not isinstance(params.tail_effect, bool):
        raise ConfigError(f"planner.modulated_ds.tail_effect: expected true or false, got "
                          f"{params.tail_effect!r}")


@pytree_dataclass
class Obstacles:
    """K convex obstacles: ellipses (a circle has equal semi-axes), margins included.

    centre: (K, 2) [m];  semi_axes: (K, 2) (A, B) along the obstacle's own x and y [m]
    orientation: (K,) angle of the obstacle's x axis in W [rad];  velocity: (K, 2) [m/s]
    visible: (K,) v in [0, 1]: 1 seen by the planner, 0 not (weighs the obstacle out)
    """

    centre: jnp.ndarray
    semi_axes: jnp.ndarray
    orientation: jnp.ndarray
    velocity: jnp.ndarray
    visible: jnp.ndarray


def ellipses(centre, semi_axes, orientation, velocity, visible, margin) -> Obstacles:
    """Ellipses (K,) inflated by ``margin`` [m] on each semi-axis (the boundary with margin
    is the ellipse of semi-axes A + m, B + m, as in Huber's implementation)."""
    return Obstacles(centre=centre, semi_axes=semi_axes + jnp.asarray(margin)[..., None],
                     orientation=orientation, velocity=velocity, visible=visible)


def pedestrian_obstacles(params: ModulatedDS, view: PlannerView) -> Obstacles:
    """The pedestrians of ``view`` as circles of radius r_p + clearance + safety_margin."""
    radius = view.ped_radius + params.clearance + params.safety_margin
    return Obstacles(centre=view.ped_position, semi_axes=jnp.stack([radius, radius], -1),
                     orientation=jnp.zeros_like(radius), velocity=view.ped_velocity,
                     visible=view.ped_visible)


class ObstacleFrame(NamedTuple):
    """Where a point sits relative to one obstacle.

    gamma: () Γ [-];  normal: (2,) n = ∇Γ/‖∇Γ‖;  reference: (2,) r from the centre;
    radius: () R, the boundary's distance from the centre along r [m]
    """

    gamma: jnp.ndarray
    normal: jnp.ndarray
    reference: jnp.ndarray
    radius: jnp.ndarray


def _rotate(angle, v):
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def _unit(v):
    """v/‖v‖ (2,), e_x where ‖v‖² < DIRECTION_EPS; finite gradients everywhere."""
    ok = jnp.sum(v * v) > DIRECTION_EPS
    e_x = jnp.array([1.0, 0.0], v.dtype)
    safe = jnp.where(ok, v, e_x)
    return jnp.where(ok, safe / jnp.sqrt(jnp.sum(safe * safe)), e_x)


def ellipse_frame(position, centre, semi_axes, orientation) -> ObstacleFrame:
    """Γ, normal, reference direction and boundary radius of the ellipse (centre (2,),
    semi_axes (2,) [m], orientation () [rad]) at ``position`` (2,) [m].

    Γ = √((x/A)² + (y/B)²) with (x, y) = Rᵀ(ξ − c): the radial distance ‖ξ − c‖/R(ξ) of
    Huber et al. 2019 (eq. of Γ for star-shaped obstacles, reference point at the centre)."""
    p = _rotate(-orientation, position - centre)
    gamma = smooth.safe_norm(p / semi_axes)
    u = _unit(p)
    radius = 1.0 / jnp.sqrt(jnp.sum((u / semi_axes) ** 2))
    # ∇Γ ∝ (x/A², y/B²): its direction from the unit ray u (so that it never vanishes
    # where p does).
    normal = _rotate(orientation, _unit(u / semi_axes**2))
    return ObstacleFrame(gamma=gamma, normal=normal, reference=_rotate(orientation, u),
                         radius=radius)


def circle_frame(position, centre, radius) -> ObstacleFrame:
    """:func:`ellipse_frame` of the circle (centre (2,), radius () [m]): Γ = ‖ξ − c‖/R."""
    return ellipse_frame(position, centre, jnp.stack([radius, radius]),
                         jnp.zeros((), jnp.result_type(radius, float)))


def eigenvalue_shift(gamma, reactivity):
    """δ(Γ) of D = diag(1 − δ, 1 + δ) for a fully present obstacle [-]: Γ^(−1/ρ) outside
    (Γ ≥ 1), 1 + tanh((1 − Γ)/ρ) inside (C¹ at Γ = 1, in [1, 2): bounded as Γ → 0)."""
    outside = gamma >= 1.0
    g_out = jnp.where(outside, gamma, 1.0)
    g_in = jnp.where(outside, 1.0, gamma)
    return jnp.where(outside, g_out ** (-1.0 / reactivity),
                     1.0 + jnp.tanh((1.0 - g_in) / reactivity))


def velocity_fade(gamma, reactivity):
    """η(Γ) = min(1, Γ^(−1/ρ)) [-]: how much of an obstacle's velocity the robot takes on
    (1 on and inside the boundary, where impenetrability needs all of it)."""
    outside = gamma >= 1.0
    return jnp.where(outside, jnp.where(outside, gamma, 1.0) ** (-1.0 / reactivity), 1.0)


def cutoff(surface_distance, cutoff_distance):
    """χ(s) [-]: 1 for s ≤ c/2, 0 for s ≥ c, the C¹ smoothstep 1 − (3τ² − 2τ³) between
    (τ = (s − c/2)/(c/2)); s: radial surface distance [m], c: ``cutoff_distance`` [m]."""
    half = 0.5 * cutoff_distance
    tau = jnp.clip((surface_distance - half) / half, 0.0, 1.0)
    return 1.0 - tau * tau * (3.0 - 2.0 * tau)


def modulation_matrix(frame: ObstacleFrame, shift):
    """M = E D E⁻¹ (2, 2) with E = [r, t], t ⊥ n, D = diag(1 − δ, 1 + δ), δ = ``shift``."""
    t = jnp.stack([-frame.normal[1], frame.normal[0]])
    e = jnp.stack([frame.reference, t], -1)
    return e @ jnp.diag(jnp.stack([1.0 - shift, 1.0 + shift])) @ jnp.linalg.inv(e)


def modulate(velocity, frame: ObstacleFrame, shift, tail_effect: bool = False):
    """E D E⁻¹ ``velocity`` (2,) [m/s] with the tail-effect rule of the module docstring.

    In E's coordinates velocity = a r + b t (E⁻¹ in closed form, det E = ⟨r, n⟩ > 0); the
    sign of a is the sign of ⟨velocity, n⟩ (t ⊥ n), so a < 0 is an approach."""
    r, n = frame.reference, frame.normal
    t = jnp.stack([-n[1], n[0]])
    det = r[0] * n[0] + r[1] * n[1]
    a = (t[1] * velocity[0] - t[0] * velocity[1]) / det
    b = (-r[1] * velocity[0] + r[0] * velocity[1]) / det
    approach = jnp.minimum(a, 0.0)
    if tail_effect:
        # Receding: scaled by 1 − min(δ, 1) ≥ 0, never turned inwards inside.
        a_mod = a - shift * approach - jnp.minimum(shift, 1.0) * (a - approach)
    else:
        a_mod = a - shift * approach
    return a_mod * r + (1.0 + shift) * b * t


def _log_softplus(z):
    """log(softplus(z)) without underflow for very negative z (where it is z)."""
    low = z < -20.0
    return jnp.where(low, z, jnp.log(jax.nn.softplus(jnp.where(low, 0.0, z))))


def obstacle_weights(gamma, presence):
    """ω (K,): ω_k ∝ w_k / d_k, d_k = ε softplus((Γ_k − 1)/ε), summing to one over the
    obstacles with presence w_k > PRESENCE_FLOOR (all zero when there is none).

    gamma: (K,) Γ;  presence: (K,) w = v χ in [0, 1]. Computed as a masked softmax of
    log w_k − log d_k, so neither a deep penetration (d → 0) nor a far obstacle
    overflows."""
    present = presence > PRESENCE_FLOOR
    log_d = math.log(GAMMA_WIDTH) + _log_softplus((gamma - 1.0) / GAMMA_WIDTH)
    logit = jnp.log(jnp.maximum(presence, PRESENCE_FLOOR)) - log_d
    top = jnp.max(jnp.where(present, logit, -jnp.inf))
    top = jax.lax.stop_gradient(jnp.where(jnp.any(present), top, 0.0))
    # logit − top ≤ 0 for every present obstacle (top is their maximum), so exp never
    # overflows; no clamp at 0, whose derivative at the maximum itself (a tie) would halve
    # the closest obstacle's share of the derivative.
    e = jnp.exp(jnp.where(present, logit - top, -jnp.inf))
    total = jnp.sum(e)
    return e / jnp.where(total > 0.0, total, 1.0)


class Modulation(NamedTuple):
    """The pieces of one modulated velocity (K obstacles), for tests and plots.

    velocity: (2,) combined ξ̇ before the speed limit [m/s];  carried: (2,) ū = Σ ω_k u_k,
    the obstacles' faded velocity the robot takes on [m/s];  per_obstacle: (K, 2) ξ̇_k;
    weights: (K,) ω;  gamma: (K,) Γ;  presence: (K,) w = v χ
    """

    velocity: jnp.ndarray
    carried: jnp.ndarray
    per_obstacle: jnp.ndarray
    weights: jnp.ndarray
    gamma: jnp.ndarray
    presence: jnp.ndarray


def modulation(params: ModulatedDS, position, nominal, obstacles: Obstacles) -> Modulation:
    """The nominal velocity ``nominal`` (2,) [m/s] at ``position`` (2,) [m], modulated
    around ``obstacles`` (module docstring; ρ, cutoff and tail effect from ``params``)."""
    frames = jax.vmap(ellipse_frame, in_axes=(None, 0, 0, 0))(
        position, obstacles.centre, obstacles.semi_axes, obstacles.orientation)
    surface = (frames.gamma - 1.0) * frames.radius
    presence = obstacles.visible * cutoff(surface, params.cutoff_distance)
    shift = presence * eigenvalue_shift(frames.gamma, params.reactivity)
    carried = ((presence * velocity_fade(frames.gamma, params.reactivity))[:, None]
               * obstacles.velocity)

    def one(frame, delta, u):
        return u + modulate(nominal - u, frame, delta, params.tail_effect)

    per_obstacle = jax.vmap(one)(frames, shift, carried)
    weights = obstacle_weights(frames.gamma, presence)
    velocity = nominal + jnp.sum(weights[:, None] * (per_obstacle - nominal), 0)
    return Modulation(velocity=velocity, carried=jnp.sum(weights[:, None] * carried, 0),
                      per_obstacle=per_obstacle, weights=weights,
                      gamma=frames.gamma, presence=presence)


def limit_speed(velocity, max_speed):
    """velocity (2,) scaled down to |velocity| ≤ max_speed [m/s] (direction kept)."""
    return velocity * (max_speed / jnp.maximum(smooth.safe_norm(velocity), max_speed))


def modulated_velocity(params: ModulatedDS, position, attractor, max_speed,
                       obstacles: Obstacles):
    """World-frame desired velocity (2,) [m/s] at ``position`` (2,): the linear DS to
    ``attractor`` (2,) modulated around ``obstacles``, |ξ̇ − ū| ≤ ``max_speed`` (the speed
    limit in the obstacles' frame; see the module docstring)."""
    nominal = linear_ds_velocity(LinearDS(gain=params.gain, lookahead=params.lookahead),
                                 position, attractor, max_speed)
    mod = modulation(params, position, nominal, obstacles)
    return mod.carried + limit_speed(mod.velocity - mod.carried, max_speed)


def tracked_point(params: ModulatedDS, pose):
    """The look-ahead point (2,) [m] of robot pose (3,)."""
    return look_ahead_point(pose, params.lookahead)


def modulated_command(params: ModulatedDS, pose, time, view: PlannerView):
    """Nominal (v_u, ω_u) (2,): the look-ahead point follows the linear DS to
    ``view.attractor`` modulated around the pedestrians of ``view`` (invisible ones weighed
    out), at ≤ ``view.max_speed``. Time-invariant (the obstacles move through ``view``)."""
    velocity = modulated_velocity(params, tracked_point(params, pose), view.attractor,
                                  view.max_speed, pedestrian_obstacles(params, view))
    return unicycle_command(pose, velocity, params.lookahead)


#: What the tuner and the sensitivity study may vary (``planner.<field>``), and over which
#: range: the safety margin from 0 (the bumper circle just touches the leg where the tracked
#: point meets the boundary) to 0.5 m (an exclusion radius of 0.5 + r_b + r_p ≈ 1 m about an
#: adult's centre: wider, and the crowd's bystanders 0.8–1.6 m beside the path close the
#: passage); the reactivity ρ a factor 4 either side of the paper's ρ = 1 (below: the
#: modulation acts only near the boundary; above: it turns the robot away from further out);
#: the nominal DS's gain K as for the linear DS.
TUNABLE = {
    "safety_margin": TunableParam(0.0, 0.5, unit="m"),
    "reactivity": TunableParam(0.25, 4.0, log=True),
    "gain": TunableParam(0.2, 5.0, log=True, unit="1/s"),
}

PLANNER = Planner(tracked_point=tracked_point, command=modulated_command,
                  params_type=ModulatedDS, tunable=TUNABLE)
