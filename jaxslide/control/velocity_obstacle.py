"""Velocity-obstacle driver assist (the paper's comparison mode, Experiment B; after Gonon,
Paez-Granados and Billard 2021, "Reactive navigation in crowds for non-holonomic robots with
convex bounding shape", RA-L).

The operator commands a world-frame velocity ``u_op`` of the robot's tracked point (in
simulation: a constant heading towards the attractor at the scenario's nominal speed, 0.65 m/s
in the paper's runs). The assist replaces it by the closest velocity that keeps the robot's
shape out of every visible pedestrian's truncated velocity obstacle over the horizon τ:

    u* = argmin ||u − u_op||²   s.t.   ⟨a_i, u⟩ ≤ b_i (one half-plane per pedestrian),
                                       |u| ≤ v_max,

then converts u* to (v, ω) for the unicycle (:func:`unicycle_command` on the tracked point).

Robot shape. The tracked point sits ``lookahead`` ahead of the axle; its default is the
bumper centre l, so the shape is the bumper's circle (r_b about the bumper centre) and the
velocity the QP constrains is exactly that circle's centre velocity (a point ahead of the axle
is fully actuated: :func:`unicycle_command` inverts its kinematics). The planar backend
touches pedestrians only through the front bumper, which this circle contains. For another
``lookahead`` d the circle about the tracked point of radius r_b + |d − l| covers the bumper
circle (conservative by |d − l|; :func:`robot_radius` smooths |·| at d = l, 1 mm wider there). The real Qolo's body behind the bumper is not in this
circle: ``margin`` enlarges it.

Half-planes (ORCA's construction, van den Berg et al. 2011, with the robot taking the whole
avoidance effort, since the simulated pedestrians do not react): with p = x_ped − x_robot,
R = r_robot + r_ped + margin, the truncated velocity obstacle of pedestrian i is the set of
relative velocities u − v_ped that bring the circles within R in [0, τ] (the cone of apex 0
tangent to the disc (p/τ, R/τ), cut by that disc). It is convex; its constraint is the
half-plane tangent to its boundary at the point closest to the operator's relative velocity
u_op − v_ped (a cap point or a leg point). When the circles overlap (|p| < R) the constraint
asks for separation along p at (R − |p|)/τ, which meets the leg constraint at |p| = R.
The half-plane is a continuous function of the geometry except where the closest boundary
point is not unique (a relative velocity exactly along p beyond the cap: the left/right
choice of the pass), and it has a finite derivative everywhere (every division and square
root is guarded on both branches of each ``where``).

Invisible pedestrians (``view.ped_visible`` = 0, the adversarial one) do not constrain:
their b_i is relaxed by ``INVISIBLE_RELAXATION`` · (1 − visible) m/s, which puts the line far
outside the speed disc; they are weighed out, not indexed away.

The QP solver (:func:`project_onto_polygon_disc`) is exact and of static cost: in 2-D the
projection onto {⟨a_i, u⟩ ≤ b_i} ∩ {|u| ≤ r} lies at u_op, on one constraint's boundary (the
projection onto a line or onto the circle), or at a vertex (two lines, or a line and the
circle). All 2 + M + M(M − 1)/2 + 2M candidates are formed at once, and the feasible one
closest to u_op is taken. Its derivative is the active set's (the implicit-function
derivative of the KKT system), exact, in forward and reverse mode. An empty feasible set (a
crowd that leaves no safe velocity within v_max) falls back to the candidate of least
constraint violation.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.control import smooth
from jaxslide.control.planner import (Planner, PlannerView, TunableParam, look_ahead_point,
                                     unicycle_command)
from jaxslide.geometry import QOLO_BUMPER_OFFSET, QOLO_BUMPER_RADIUS
from jaxslide.pytree import pytree_dataclass

#: How far an invisible pedestrian's half-plane is pushed out [m/s]: far beyond any speed
#: disc (Qolo's top speed is below 2 m/s), so it never meets a feasible candidate.
INVISIBLE_RELAXATION = 1.0e3
#: Feasibility tolerance of a candidate, relative to the size of the constraint's terms
#: (a multiple of float32's ε: candidates on a boundary miss it by rounding only).
FEASIBILITY_RTOL = 1.0e-5
#: Guard for divisions by a norm or a determinant that may be zero (the branch is not used
#: then, but its derivative must stay finite).
_TINY = 1.0e-12

#: ε of the robot circle's radius r_b + √((d − l)² + ε²) [m]: |d − l| made smooth at d = l,
#: at the cost of 1 mm of extra clearance there.
COVER_SMOOTHING = 1.0e-3

#: Allowed ranges of the parameters (closed intervals) [s, m, m, m].
RANGES = {
    "horizon": (0.1, 20.0),
    "margin": (0.0, 2.0),
    "lookahead": (0.05, 1.0),
    "arrival_radius": (0.01, 5.0),
}


@pytree_dataclass
class VOAssist:
    """Velocity-obstacle driver assist parameters (every field is a tunable leaf).

    horizon: () τ, time horizon of the truncated velocity obstacles [s], in [0.1, 20]
    margin: () safety margin added to the combined radius r_robot + r_ped [m], in [0, 2]
    lookahead: () d, distance of the tracked point ahead of the axle [m], in [0.05, 1];
        default the bumper centre l (the robot's circle is then exactly the bumper circle)
    arrival_radius: () within this distance of the attractor the operator slows down
        linearly to zero [m], in [0.01, 5] (beyond it: the nominal speed, constant heading)
    """

    horizon: float = 2.0
    margin: float = 0.05
    lookahead: float = QOLO_BUMPER_OFFSET
    arrival_radius: float = 0.3

    def __post_init__(self):
        # Validated where the values are plain numbers (config files, defaults); traced or
        # array leaves (inside jit, vmap, grad) pass through.
        for name, (lo, hi) in RANGES.items():
            value = getattr(self, name)
            if isinstance(value, (int, float)) and not lo <= value <= hi:
                raise ValueError(f"VOAssist.{name} must be in [{lo}, {hi}], got {value!r}")


def _safe_div(x, y):
    """x / y with y replaced by 1 where |y| ≤ _TINY (finite value and derivative there)."""
    ok = jnp.abs(y) > _TINY
    return jnp.where(ok, x / jnp.where(ok, y, 1.0), 0.0)


def _safe_sqrt(x):
    """√max(x, 0) with a finite derivative at and below 0."""
    ok = x > _TINY
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _perp(a):
    """a rotated by +90°."""
    return jnp.stack([-a[..., 1], a[..., 0]], -1)


def robot_radius(params: VOAssist):
    """() radius [m] of the circle about the tracked point that covers the bumper circle:
    r_b + √((d − l)² + ε²) ≥ r_b + |d − l|, with ε = COVER_SMOOTHING (smooth in the
    look-ahead d, so a tuner can move d through the bumper centre l)."""
    offset = params.lookahead - QOLO_BUMPER_OFFSET
    return QOLO_BUMPER_RADIUS + jnp.sqrt(offset * offset + COVER_SMOOTHING ** 2)


def velocity_obstacle_half_plane(relative_position, relative_velocity, combined_radius,
                                 horizon):
    """The ORCA half-plane of one truncated velocity obstacle (robot takes all the effort).

    relative_position: (2,) p = x_ped − x_robot [m];  relative_velocity: (2,) the operator's
    u_op − v_ped [m/s];  combined_radius: () R [m];  horizon: () τ [s].
    Returns (normal (2,), offset ()): the allowed relative velocities w satisfy
    ⟨normal, w⟩ ≥ offset, normal the unit outward normal of the velocity obstacle at the
    boundary point closest to ``relative_velocity`` (the overlap rule when |p| < R).
    """
    p, w_op, r, tau = relative_position, relative_velocity, combined_radius, horizon
    dist_sq = jnp.sum(p * p)
    dist = smooth.safe_norm(p)
    # Cap: the relative velocity's closest boundary point is on the disc (p/τ, R/τ).
    w = w_op - p / tau
    w_norm = smooth.safe_norm(w)
    dot = jnp.sum(w * p)
    on_cap = (dot < 0.0) & (dot * dot > r * r * w_norm * w_norm)
    cap_normal = jnp.stack([_safe_div(w[0], w_norm), _safe_div(w[1], w_norm)])
    cap_offset = (r + jnp.sum(cap_normal * p)) / tau
    # Legs: the two tangents from the apex 0 to the disc of radius R about p.
    leg = _safe_sqrt(dist_sq - r * r)
    left = jnp.stack([p[0] * leg - p[1] * r, p[0] * r + p[1] * leg])
    right = jnp.stack([p[0] * leg + p[1] * r, -p[0] * r + p[1] * leg])
    direction = jnp.where(_cross(p, w) > 0.0, left, right)
    direction = direction / jnp.maximum(dist_sq, _TINY)
    n = _perp(direction)
    # Outward: away from p, which lies inside the cone.
    leg_normal = jnp.where(jnp.sum(n * p) > 0.0, -n, n)
    # Overlap: separate along p at (R − |p|)/τ (continuous with the legs at |p| = R).
    away = -jnp.stack([_safe_div(p[0], dist), _safe_div(p[1], dist)])
    away = jnp.where(dist > _TINY, away, jnp.array([-1.0, 0.0], p.dtype))
    overlap = dist <= r
    normal = jnp.where(overlap, away, jnp.where(on_cap, cap_normal, leg_normal))
    offset = jnp.where(overlap, (r - dist) / tau, jnp.where(on_cap, cap_offset, 0.0))
    return normal, offset


def _vertices(a, b, i, j):
    """Intersections (K, 2) of the lines ⟨a_i, u⟩ = b_i and ⟨a_j, u⟩ = b_j for index arrays
    i, j (K,), and whether each exists (the lines are not parallel) (K,)."""
    if i.size == 0:
        return jnp.zeros((0, 2), a.dtype), jnp.zeros((0,), bool)
    ai, aj, bi, bj = a[i], a[j], b[i], b[j]
    det = _cross(ai, aj)
    ok = jnp.abs(det) > _TINY * jnp.sqrt(jnp.sum(ai * ai, -1) * jnp.sum(aj * aj, -1))
    x = _safe_div(bi * aj[:, 1] - bj * ai[:, 1], det)
    y = _safe_div(ai[:, 0] * bj - aj[:, 0] * bi, det)
    return jnp.stack([x, y], -1), ok


def _line_circle(a, b, radius):
    """Intersections (2M, 2) of each line ⟨a_i, u⟩ = b_i with the circle |u| = radius, and
    whether each exists (2M,)."""
    a_sq = jnp.sum(a * a, axis=-1)
    foot = _safe_div(b, a_sq)[:, None] * a
    half_chord_sq = radius * radius - jnp.sum(foot * foot, axis=-1)
    tangent = _perp(a) * _safe_div(1.0, jnp.sqrt(jnp.maximum(a_sq, _TINY)))[:, None]
    half_chord = _safe_sqrt(half_chord_sq)[:, None] * tangent
    ok = (a_sq > _TINY) & (half_chord_sq >= 0.0)
    return jnp.concatenate([foot + half_chord, foot - half_chord]), jnp.concatenate([ok, ok])


def _least_violation(a, b, radius):
    """argmin over |u| ≤ radius of max_i (⟨â_i, u⟩ − b̂_i), the normalised constraints' worst
    violation [m/s], by enumeration: the optimum of this convex piecewise-linear function on
    a disc is a point where three pieces meet, a point of the circle where two meet, or the
    circle point −radius · â_i that one piece alone prefers. Returns (u (2,), violation ())."""
    m = a.shape[0]
    norm = jnp.sqrt(jnp.maximum(jnp.sum(a * a, axis=-1), _TINY))[:, None]
    a_hat, b_hat = a / norm, b / norm[:, 0]
    candidates, valid = [-radius * a_hat], [jnp.ones(m, bool)]
    i, j = np.triu_indices(m, k=1)
    # Where pieces i and j are equal: the line ⟨â_i − â_j, u⟩ = b̂_i − b̂_j.
    c, ok = _line_circle(a_hat[i] - a_hat[j], b_hat[i] - b_hat[j], radius)
    candidates.append(c)
    valid.append(ok)
    if m >= 3:
        ijk = np.array(list(itertools.combinations(range(m), 3))).T
        d = a_hat[ijk[0]]
        rows = jnp.stack([d - a_hat[ijk[1]], d - a_hat[ijk[2]]], 1)           # (T, 2, 2)
        rhs = jnp.stack([b_hat[ijk[0]] - b_hat[ijk[1]], b_hat[ijk[0]] - b_hat[ijk[2]]], 1)
        two = np.arange(2 * ijk.shape[1])
        c, ok = _vertices(rows.reshape(-1, 2), rhs.reshape(-1), two[0::2], two[1::2])
        candidates.append(c)
        valid.append(ok)
    c = jnp.concatenate(candidates)
    ok = jnp.concatenate(valid) & (smooth.safe_norm(c) <= radius * (1.0 + FEASIBILITY_RTOL))
    violation = jnp.max(c @ a_hat.T - b_hat, axis=-1)
    best = jnp.argmin(jnp.where(ok, violation, jnp.inf))
    return c[best], violation[best]


def project_onto_polygon_disc(target, a, b, radius):
    """argmin ||u − target||² s.t. a u ≤ b, |u| ≤ radius, exactly, at static cost (2-D).

    target: (2,);  a: (M, 2) constraint normals (any length > 0);  b: (M,);  radius: () > 0.
    Returns (u (2,), feasible ()): ``feasible`` is 1.0 when the constraints admit a point
    (then u is the projection), 0.0 when they do not (then u is the point of the disc of
    least worst violation of the normalised half-planes, :func:`_least_violation`, as ORCA
    falls back to). M may be 0.
    """
    m = a.shape[0]
    dtype = target.dtype
    a_sq = jnp.sum(a * a, axis=-1)                                      # (M,)
    t_norm = smooth.safe_norm(target)
    # The optimum is the target, its projection onto the disc, onto one line, a vertex of
    # two lines, or a point where one line crosses the circle.
    excess = a @ target - b
    i, j = np.triu_indices(m, k=1)
    pairs, pairs_ok = _vertices(a, b, i, j)
    chords, chords_ok = _line_circle(a, b, radius)
    c = jnp.concatenate([target[None], (target * radius / jnp.maximum(t_norm, radius))[None],
                         target - _safe_div(excess, a_sq)[:, None] * a, pairs, chords])
    ok = jnp.concatenate([jnp.ones(2, bool), a_sq > _TINY, pairs_ok, chords_ok])
    # Feasible within a tolerance that follows the size of each constraint's terms.
    c_norm = smooth.safe_norm(c)
    feasible = ok & (c_norm - radius <= FEASIBILITY_RTOL * (1.0 + radius))
    if m:
        line_tol = FEASIBILITY_RTOL * (1.0 + jnp.abs(b) + jnp.sqrt(a_sq) * c_norm[:, None])
        feasible = feasible & jnp.all(c @ a.T - b <= line_tol, axis=-1)
    distance = jnp.sum((c - target) ** 2, axis=-1)
    any_feasible = jnp.any(feasible)
    projection = c[jnp.argmin(jnp.where(feasible, distance, jnp.inf))]
    if m == 0:
        return projection, any_feasible.astype(dtype)
    fallback, _ = _least_violation(a, b, radius)
    return jnp.where(any_feasible, projection, fallback), any_feasible.astype(dtype)


def operator_velocity(params: VOAssist, point, view: PlannerView):
    """The operator's command (2,) [m/s]: ``view.max_speed`` towards ``view.attractor`` from
    the tracked point (2,), slowing linearly within ``arrival_radius`` of it."""
    offset = view.attractor - point
    return view.max_speed * offset / jnp.maximum(smooth.safe_norm(offset),
                                                 params.arrival_radius)


def constraints(params: VOAssist, point, operator, view: PlannerView):
    """The half-planes a u ≤ b of every pedestrian, (P, 2) and (P,), for the robot's circle
    about ``point`` (2,) and the operator's velocity ``operator`` (2,); invisible ones relaxed
    by INVISIBLE_RELAXATION · (1 − visible)."""
    r = robot_radius(params) + view.ped_radius + params.margin                  # (P,)
    p = view.ped_position - point                                                # (P, 2)
    w = operator - view.ped_velocity
    half_plane = lambda pi, wi, ri: velocity_obstacle_half_plane(pi, wi, ri, params.horizon)  # noqa: E731
    normal, offset = jax.vmap(half_plane)(p, w, r)
    # ⟨n, u − v_ped⟩ ≥ c  ⇔  ⟨−n, u⟩ ≤ −c − ⟨n, v_ped⟩.
    b = -offset - jnp.sum(normal * view.ped_velocity, axis=-1)
    return -normal, b + INVISIBLE_RELAXATION * (1.0 - view.ped_visible)


def assisted_velocity(params: VOAssist, pose, view: PlannerView):
    """(u* (2,), u_op (2,), feasible ()) at robot pose (3,): the corrected and the operator's
    world-frame velocity of the tracked point [m/s], and 1.0 where a safe velocity exists."""
    point = tracked_point(params, pose)
    operator = operator_velocity(params, point, view)
    a, b = constraints(params, point, operator, view)
    u, feasible = project_onto_polygon_disc(operator, a, b, view.max_speed)
    return u, operator, feasible


def tracked_point(params: VOAssist, pose):
    """The look-ahead point (2,) [m] of robot pose (3,): the centre of the robot's circle."""
    return look_ahead_point(pose, params.lookahead)


def assist_command(params: VOAssist, pose, time, view: PlannerView):
    """Nominal (v_u, ω_u) (2,) [m/s, rad/s]: the operator's command corrected out of the
    visible pedestrians' velocity obstacles (time-invariant)."""
    u, _, _ = assisted_velocity(params, pose, view)
    return unicycle_command(pose, u, params.lookahead)


#: What the tuner and the sensitivity study may vary (``planner.<field>``), and over which
#: range: the margin from 0 to 0.5 m (as the modulated DS's safety margin), and the horizon τ
#: from 0.5 s (a walker at 1.2 m/s is 0.6 m away when it starts to count: later than Qolo's
#: 2 m/s² can brake from 0.65 m/s plus the bumper's reach) to 5 s (among 8 pedestrians the
#: velocity obstacles then cover most of the speed disc and the assist stalls the operator).
TUNABLE = {
    "margin": TunableParam(0.0, 0.5, unit="m"),
    "horizon": TunableParam(0.5, 5.0, log=True, unit="s"),
}

PLANNER = Planner(tracked_point=tracked_point, command=assist_command, params_type=VOAssist,
                  tunable=TUNABLE)
