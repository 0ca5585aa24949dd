"""The modulated-DS planner (SPEC §5, Huber et al. 2019): impenetrability of circles and
ellipses, convergence to the attractor around a static and a moving obstacle, the weights,
finite gradients on and inside a boundary, a hand-worked E D E⁻¹, and the planner inside
``simulate``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide import stages
from jaxslide.control import linear_ds
from jaxslide.control import modulated_ds as mds
from jaxslide.control.planner import PlannerView
from jaxslide.geometry import QOLO_BUMPER_OFFSET, QOLO_BUMPER_RADIUS
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
from jaxslide.simulate import SimConfig, SimParams, simulate
from jaxslide.validate import ConfigError

#: float32 rounding of ⟨ξ̇, n⟩ for |ξ̇| ≤ 1 m/s on a boundary [m/s].
NORMAL_ATOL = 1e-5
#: How far below Γ = 1 an Euler step of ≤ 1 cm may land by float32 rounding [-].
GAMMA_ATOL = 1e-5
#: The attractor reached within this distance [m] (the brief's 5 cm).
GOAL_TOL = 0.05
#: float32 agreement of two evaluations of the same formula (hand vs. module) [m/s].
VELOCITY_ATOL = 1e-6
#: jvp against central differences in float64 (step 1e-6) [-].
FD_RTOL = 1e-5

#: A contact-free run's force on the bystanders (the softplus contact force far from
#: contact) [N·s].
IMPULSE_ATOL = 1e-3

DT = 0.01  # Euler step of the flow integrations [s]
PARAMS = mds.ModulatedDS()
_modulation = jax.jit(mds.modulation)
_command = jax.jit(mds.modulated_command)


def _one(centre, semi_axes, orientation=0.0, velocity=(0.0, 0.0), margin=0.0):
    """One obstacle as (1,)-batched Obstacles."""
    return mds.ellipses(jnp.asarray([centre], float), jnp.asarray([semi_axes], float),
                        jnp.asarray([orientation], float), jnp.asarray([velocity], float),
                        jnp.ones(1), margin)


CIRCLE = _one((0.0, 0.0), (0.6, 0.6))
#: 0.8 × 0.4 m ellipse turned by 0.5 rad with a 0.1 m margin: 0.9 × 0.5 with the margin.
ELLIPSE = _one((0.0, 0.0), (0.8, 0.4), orientation=0.5, margin=0.1)


def _boundary(obstacles, gamma, angles):
    """Points (M, 2) at level Γ of the single ellipse in ``obstacles``, one per ray angle."""
    a, b = np.asarray(obstacles.semi_axes[0], float)
    phi = float(obstacles.orientation[0])
    local = gamma * np.stack([a * np.cos(angles), b * np.sin(angles)], -1)
    c, s = np.cos(phi), np.sin(phi)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(obstacles.centre[0])


@jax.jit
def _velocities(params, points, attractor, obstacles):
    """The modulated field (M, 2) at points (M, 2), max_speed 1 m/s."""
    return jax.vmap(mds.modulated_velocity, in_axes=(None, 0, None, None, None))(
        params, points, attractor, 1.0, obstacles)


def _field(obstacles, attractor, params=PARAMS):
    attractor = jnp.asarray(attractor, jnp.float32)
    return lambda points: _velocities(params, points, attractor, obstacles)


@jax.jit
def _frames(points, obstacles):
    """The frames of the single obstacle of ``obstacles`` at points (M, 2)."""
    return jax.vmap(mds.ellipse_frame, in_axes=(0, None, None, None))(
        points, obstacles.centre[0], obstacles.semi_axes[0], obstacles.orientation[0])


@jax.jit
def _lowest_gamma_on_flows(starts, attractor, obstacles):
    """Least Γ met by Euler flows (600 steps of DT) from starts (M, 2)."""
    def step(x, _):
        x = x + DT * _velocities(PARAMS, x, attractor, obstacles)
        return x, _frames(x, obstacles).gamma.min()

    return jax.lax.scan(step, starts, None, length=600)[1].min()


@pytest.mark.parametrize("obstacles", [CIRCLE, ELLIPSE], ids=["circle", "ellipse"])
def test_no_inward_velocity_on_the_boundary_and_flows_stay_out(obstacles):
    angles = np.linspace(0, 2 * np.pi, 181)[:-1]
    attractors = [(3.0, 0.0), (0.0, -2.5), (-2.0, 1.5), (1.2, 1.2)]
    edge = jnp.asarray(_boundary(obstacles, 1.0, angles), jnp.float32)
    normal = _frames(edge, obstacles).normal
    for attractor in attractors:
        for tail in (False, True):
            v = _field(obstacles, attractor, params=mds.ModulatedDS(tail_effect=tail))(edge)
            inward = np.asarray(jnp.sum(v * normal, -1))
            assert inward.min() >= -NORMAL_ATOL, (attractor, tail, inward.min())
            # The flow is not stopped on the boundary except at the one stagnation point.
            assert (np.linalg.norm(np.asarray(v), axis=-1) > 0.1).mean() > 0.9
        # Near the boundary the inward component is at most (1 − 1/Γ) of the nominal's.
        for gamma in (1.001, 1.02, 1.1):
            near = jnp.asarray(_boundary(obstacles, gamma, angles), jnp.float32)
            v = _field(obstacles, attractor)(near)
            inward = np.asarray(jnp.sum(v * _frames(near, obstacles).normal, -1))
            assert inward.min() >= -(1 - 1 / gamma) - NORMAL_ATOL

    # Euler flows from rings of starts around the obstacle, towards attractors behind it.
    starts = jnp.asarray(np.concatenate([_boundary(obstacles, g, angles[::3])
                                         for g in (1.05, 1.5, 3.0)]), jnp.float32)
    for attractor in attractors[:3]:
        lowest = float(_lowest_gamma_on_flows(starts, jnp.asarray(attractor, jnp.float32),
                                              obstacles))
        assert lowest >= 1.0 - GAMMA_ATOL, (attractor, lowest)


def _integrate(obstacles_at, attractor, starts, steps, params=PARAMS):
    """Euler flow of the modulated DS with obstacles_at(t) -> Obstacles; returns the final
    points (M, 2) and the least Γ (relative to the moving obstacle) met on the way."""
    attractor = jnp.asarray(attractor, jnp.float32)

    def step(x, k):
        obstacles = obstacles_at(k * DT)
        v = jax.vmap(lambda p: mds.modulated_velocity(params, p, attractor, 1.0, obstacles))(x)
        x = x + DT * v
        return x, _frames(x, obstacles_at((k + 1) * DT)).gamma.min()

    x, lowest = jax.jit(lambda s: jax.lax.scan(step, s, jnp.arange(steps)))(starts)
    return np.asarray(x), float(lowest.min())


def test_reaches_the_attractor_around_a_static_and_a_moving_obstacle():
    attractor = (4.0, 0.0)
    # Behind a circle of radius 0.6 at (2, 0), off the axis (on it lies the saddle of the
    # modulated field, as for any continuous avoidance field).
    y = np.array([-1.0, -0.6, -0.3, -0.1, 0.1, 0.3, 0.6, 1.0])
    starts = jnp.asarray(np.stack([np.zeros_like(y), y], -1), jnp.float32)
    static = _one((2.0, 0.0), (0.6, 0.6))
    end, lowest = _integrate(lambda t: static, attractor, starts, 1500)
    assert np.linalg.norm(end - attractor, axis=-1).max() < GOAL_TOL
    assert lowest >= 1.0 - GAMMA_ATOL
    # An ellipse with its long axis across the path.
    ellipse = _one((2.0, 0.0), (0.4, 0.9), orientation=0.2, margin=0.1)
    end, lowest = _integrate(lambda t: ellipse, attractor, starts, 1500)
    assert np.linalg.norm(end - attractor, axis=-1).max() < GOAL_TOL
    assert lowest >= 1.0 - GAMMA_ATOL

    # A walker crossing the path at 0.4 m/s from below, meeting the robots mid-way.
    def walker(t):
        return _one((2.0, -2.0 + 0.4 * t), (0.6, 0.6), velocity=(0.0, 0.4))

    end, lowest = _integrate(walker, attractor, starts, 2500)
    assert np.linalg.norm(end - attractor, axis=-1).max() < GOAL_TOL
    assert lowest >= 1.0 - GAMMA_ATOL

    # A walker coming head-on along the path at 0.5 m/s: the robots step aside and let it
    # pass. The speed limit in the walker's frame keeps them out while they slide along
    # (limiting ξ̇ itself lets this walker 2.3 % into its circle, Γ = 0.977).
    def oncoming(t):
        return CIRCLE.replace(centre=jnp.stack([5.0 - 0.5 * t, 0.05])[None],
                              velocity=jnp.array([[-0.5, 0.0]]))

    end, lowest = _integrate(oncoming, attractor, starts, 2500)
    assert np.linalg.norm(end - attractor, axis=-1).max() < GOAL_TOL
    assert lowest >= 1.0 - GAMMA_ATOL


def _view(positions, velocities=None, radius=0.18, visible=None, attractor=(4.0, 0.0),
          max_speed=0.65):
    positions = jnp.asarray(positions, jnp.float32)
    p = positions.shape[0]
    return PlannerView(
        attractor=jnp.asarray(attractor, jnp.float32), max_speed=jnp.float32(max_speed),
        ped_position=positions,
        ped_velocity=(jnp.zeros((p, 2), jnp.float32) if velocities is None
                      else jnp.asarray(velocities, jnp.float32)),
        ped_radius=jnp.full((p,), radius, jnp.float32),
        ped_visible=jnp.ones(p, jnp.float32) if visible is None else jnp.asarray(visible,
                                                                                jnp.float32))


def test_weights_sum_to_one_and_an_invisible_pedestrian_changes_nothing(rng):
    pose = jnp.array([0.0, 0.0, 0.1], jnp.float32)
    point = mds.tracked_point(PARAMS, pose)
    peds = np.array([[1.2, 0.4], [1.5, -0.8], [0.4, 1.1], [2.5, 0.0]])
    view = _view(peds, velocities=[[0.0, -0.3], [0.2, 0.0], [0.0, 0.0], [-0.5, 0.1]])
    nominal = jnp.array([0.65, 0.0], jnp.float32)
    mod = _modulation(PARAMS, point, nominal, mds.pedestrian_obstacles(PARAMS, view))
    np.testing.assert_allclose(float(mod.weights.sum()), 1.0, rtol=1e-6)
    assert np.all(np.asarray(mod.weights) > 0)
    # The closest (least Γ) weighs most.
    assert int(jnp.argmax(mod.weights)) == int(jnp.argmin(mod.gamma))
    # Weights over random Γ (outside, on and inside boundaries) and presences.
    gamma = jnp.asarray(rng.uniform(0.0, 4.0, (200, 5)), jnp.float32)
    presence = jnp.asarray(rng.uniform(0.0, 1.0, (200, 5)) * (rng.uniform(size=(200, 5)) > 0.3),
                           jnp.float32)
    w = jax.jit(jax.vmap(mds.obstacle_weights))(gamma, presence)
    any_present = np.asarray(presence).max(-1) > 0
    np.testing.assert_allclose(np.asarray(w.sum(-1))[any_present], 1.0, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(w.sum(-1))[~any_present], 0.0)
    np.testing.assert_array_equal(np.asarray(w)[np.asarray(presence) == 0], 0.0)

    # An invisible pedestrian anywhere, even on the robot, changes nothing.
    command = _command
    base = command(PARAMS, pose, 0.0, view)
    for hidden in ([0.3, 0.0], [1.0, 0.1], [5.0, 5.0]):
        with_hidden = _view(np.vstack([peds, hidden]),
                            velocities=[[0.0, -0.3], [0.2, 0.0], [0.0, 0.0], [-0.5, 0.1],
                                        [1.0, 0.0]],
                            visible=[1, 1, 1, 1, 0])
        np.testing.assert_allclose(command(PARAMS, pose, 0.0, with_hidden), base,
                                   atol=VELOCITY_ATOL)
    # And a scene of only invisible pedestrians is the linear DS.
    hidden_only = _view(peds, visible=np.zeros(4))
    linear = jax.jit(linear_ds.nominal_command)(linear_ds.LinearDS(), pose, 0.0, hidden_only)
    np.testing.assert_allclose(command(PARAMS, pose, 0.0, hidden_only), linear,
                               atol=VELOCITY_ATOL)


def _view_at_gamma(params, pose, gamma, direction, velocity=(0.0, 0.0)):
    """A view with one adult whose inflated circle puts the tracked point at ``gamma``,
    the pedestrian's centre at ``direction`` from the tracked point (float64)."""
    radius = 0.18 + params.clearance + params.safety_margin
    point = np.asarray(mds.tracked_point(params, pose))
    centre = point + gamma * radius * np.asarray(direction) / np.linalg.norm(direction)
    return PlannerView(attractor=jnp.array([4.0, 0.3]), max_speed=jnp.array(0.65),
                       ped_position=jnp.asarray([centre]),
                       ped_velocity=jnp.asarray([velocity], float),
                       ped_radius=jnp.array([0.18]), ped_visible=jnp.array([1.0]))


def _drive(params, pose, view):
    v, w = mds.modulated_command(params, pose, 0.0, view)
    return v + 0.3 * w


@jax.jit
def _derivatives(params, pose, view, tangent_params, tangent_pose):
    """grad of _drive w.r.t. (params, pose), and the jvp of the command along the tangents."""
    grads = jax.grad(_drive, argnums=(0, 1))(params, pose, view)
    _, jvp = jax.jvp(lambda p, x: mds.modulated_command(p, x, 0.0, view),
                     (params, pose), (tangent_params, tangent_pose))
    return grads, jvp


@pytest.mark.parametrize("gamma", [1.0 + 1e-6, 1.0, 0.999, 0.7, 0.2])
def test_gradients_are_finite_on_and_inside_a_boundary(gamma):
    with jax.enable_x64(True):
        pose = jnp.array([0.1, -0.05, 0.2])
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), PARAMS)
        view = _view_at_gamma(PARAMS, np.asarray(pose), gamma, (1.0, 0.35),
                              velocity=(-0.2, 0.1))
        tangent_pose = jnp.array([0.3, -0.2, 0.5])
        tangent_params = jax.tree_util.tree_map(lambda x: jnp.ones_like(x) * 0.1, params)
        (g_params, g_pose), jvp = _derivatives(params, pose, view, tangent_params,
                                               tangent_pose)
        leaves = jax.tree_util.tree_leaves(g_params)
        assert all(np.isfinite(np.asarray(x)).all() for x in leaves)
        assert np.isfinite(np.asarray(g_pose)).all()
        assert np.abs(np.asarray(g_pose)).max() > 1e-3
        # The obstacle's size moves the field there; ρ only off the boundary (at Γ = 1
        # D = diag(0, 2) for every ρ).
        assert abs(float(g_params.safety_margin)) > 1e-3
        assert abs(float(g_params.clearance)) > 1e-3
        if abs(gamma - 1.0) > 1e-2:
            assert abs(float(g_params.reactivity)) > 1e-4

        # Forward mode agrees with central differences of the command.
        assert np.isfinite(np.asarray(jvp)).all() and np.abs(np.asarray(jvp)).max() > 1e-3
        h = 1e-6

        def at(s):
            shifted = jax.tree_util.tree_map(lambda p, t: p + s * t, params, tangent_params)
            return _command(shifted, pose + s * tangent_pose, 0.0, view)

        fd = (at(h) - at(-h)) / (2 * h)
        if gamma != 1.0:  # a kink of the fade η sits exactly at Γ = 1
            np.testing.assert_allclose(np.asarray(jvp), np.asarray(fd), rtol=FD_RTOL,
                                       atol=FD_RTOL)


def test_hand_worked_modulation_at_gamma_two():
    """A circle of radius 0.5 at (1, 1) and a point at Γ = 2 (1 m from the centre): the
    modulated velocity is E D E⁻¹ ξ̇ with D = diag(1 − 1/2, 1 + 1/2), in NumPy."""
    centre, radius = np.array([1.0, 1.0]), 0.5
    theta = 2.5
    r = np.array([np.cos(theta), np.sin(theta)])
    x = centre + 2 * radius * r
    t = np.array([-r[1], r[0]])
    E = np.stack([r, t], -1)
    D = np.diag([0.5, 1.5])
    approach = np.array([0.4, -0.1])  # ⟨ξ̇, r⟩ < 0
    assert approach @ r < 0
    obstacles = _one(centre, (radius, radius))
    mod = _modulation(PARAMS, jnp.asarray(x, jnp.float32), jnp.asarray(approach, jnp.float32),
                         obstacles)
    np.testing.assert_allclose(float(mod.gamma[0]), 2.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mod.velocity), E @ D @ np.linalg.inv(E) @ approach,
                               atol=VELOCITY_ATOL)
    frame = mds.circle_frame(jnp.asarray(x), jnp.asarray(centre), jnp.asarray(radius))
    np.testing.assert_allclose(np.asarray(mds.modulation_matrix(frame, 0.5)),
                               E @ D @ np.linalg.inv(E), atol=VELOCITY_ATOL)
    # Receding: the normal component is kept unless tail_effect (then E D E⁻¹ again).
    recede = np.array([-0.4, 0.3])
    assert recede @ r > 0
    kept = E @ np.diag([1.0, 1.5]) @ np.linalg.inv(E) @ recede
    np.testing.assert_allclose(np.asarray(_modulation(
        PARAMS, jnp.asarray(x, jnp.float32), jnp.asarray(recede, jnp.float32),
        obstacles).velocity), kept, atol=VELOCITY_ATOL)
    np.testing.assert_allclose(np.asarray(_modulation(
        mds.ModulatedDS(tail_effect=True), jnp.asarray(x, jnp.float32),
        jnp.asarray(recede, jnp.float32), obstacles).velocity),
        E @ D @ np.linalg.inv(E) @ recede, atol=VELOCITY_ATOL)

    # An ellipse, where the reference direction and the normal differ: Γ = 2 at
    # (x, y) = 2 (A cos s, B sin s) in its frame, n ∝ (x/A², y/B²), ρ = 2: δ = 1/√2.
    a, b, phi, s = 0.8, 0.3, 0.4, 0.9
    rot = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    local = 2 * np.array([a * np.cos(s), b * np.sin(s)])
    x = centre + rot @ local
    r = rot @ (local / np.linalg.norm(local))
    n = rot @ (local / np.array([a, b]) ** 2)
    n /= np.linalg.norm(n)
    assert abs(r @ n) < 0.9  # a genuinely non-orthogonal E
    E = np.stack([r, [-n[1], n[0]]], -1)
    delta = 2 ** -0.5
    D = np.diag([1 - delta, 1 + delta])
    approach = -0.5 * r + 0.2 * E[:, 1]
    mod = _modulation(mds.ModulatedDS(reactivity=2.0), jnp.asarray(x, jnp.float32),
                         jnp.asarray(approach, jnp.float32), _one(centre, (a, b), phi))
    np.testing.assert_allclose(float(mod.gamma[0]), 2.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mod.velocity), E @ D @ np.linalg.inv(E) @ approach,
                               atol=VELOCITY_ATOL)


def test_inside_the_field_is_bounded_and_points_out_or_along():
    """After a contact the tracked point may be inside: the velocity stays bounded
    (≤ max_speed for a static obstacle) and never points further in."""
    angles = np.linspace(0, 2 * np.pi, 73)[:-1]
    for obstacles in (CIRCLE, ELLIPSE):
        for gamma in (0.999, 0.9, 0.5, 0.1, 0.0):
            pts = jnp.asarray(_boundary(obstacles, max(gamma, 1e-9), angles), jnp.float32)
            frame = _frames(pts, obstacles)
            for attractor in ((3.0, 0.0), (-1.0, -3.0)):
                v = np.asarray(_field(obstacles, attractor)(pts))
                assert np.isfinite(v).all()
                assert np.linalg.norm(v, axis=-1).max() <= 1.0 + NORMAL_ATOL
                assert (v * np.asarray(frame.normal)).sum(-1).min() >= -NORMAL_ATOL


def test_parameters_out_of_range_are_refused_with_their_range():
    with pytest.raises(ConfigError, match=r"reactivity = 0.0 .*\[0.1, 10.0\]"):
        mds.ModulatedDS(reactivity=0.0)
    with pytest.raises(ConfigError, match="safety_margin"):
        mds.ModulatedDS(safety_margin=-0.1)
    # The default clearance keeps the bumper circle inside the inflated pedestrian circle
    # about the tracked point (margin ≥ the bumper centre's offset behind it).
    assert PARAMS.clearance == QOLO_BUMPER_RADIUS
    assert PARAMS.safety_margin > PARAMS.lookahead - QOLO_BUMPER_OFFSET
    assert stages.get_planner("modulated_ds").params_type is mds.ModulatedDS


def test_the_planner_runs_in_simulate_and_goes_around_a_standing_bystander():
    sc = generate_scenarios(ScenarioConfig(count=4, seed=3, bystanders=1, speeds=(0.65,)))
    # Scenario 0 rebuilt: the aimed-at pedestrian moved far off and hidden, the bystander
    # standing in the path 2.2 m ahead, 0.1 m to the left.
    def edit(field, value):
        return getattr(sc, field).at[0].set(jnp.asarray(value, getattr(sc, field).dtype))

    sc = sc.replace(ped_position=edit("ped_position", [[-8.0, 8.0], [2.2, 0.1]]),
                    ped_velocity=edit("ped_velocity", [[0.0, 0.0], [0.0, 0.0]]),
                    ped_step=edit("ped_step", [[0.0, 0.0], [0.0, 0.0]]),
                    ped_visible=edit("ped_visible", [0.0, 1.0]),
                    behaviour=edit("behaviour", 0))
    params = SimParams(planner=mds.ModulatedDS())
    result = simulate(params, sc, SimConfig(planner="modulated_ds", horizon=7.0, record=True))
    m, tr = result.metrics, result.trajectory
    for leaf in jax.tree_util.tree_leaves(m):
        assert np.isfinite(np.asarray(leaf, float)).all()
    pose = np.asarray(tr.pose[0])
    bumper = pose[:, :2] + QOLO_BUMPER_OFFSET * np.stack([np.cos(pose[:, 2]),
                                                          np.sin(pose[:, 2])], -1)
    ped = np.asarray(tr.ped_position[0, :, 1])
    gap = np.linalg.norm(bumper - ped, axis=-1).min()
    assert gap >= QOLO_BUMPER_RADIUS + float(sc.ped_radius[0, 1]), gap
    # Around it (to the right, away from its offset), and on past it towards the goal.
    passing = np.argmin(np.abs(pose[:, 0] - 2.2))
    assert pose[passing, 1] < -0.3
    assert pose[-1, 0] > 3.0
    # The other scenarios (a walker, an adversarial step, a standing person, each with a
    # bystander 0.9-1.6 m off the path): no bystander is touched.
    assert np.asarray(m.bystander_impulse).max() < IMPULSE_ATOL


def test_derivatives_with_several_obstacles_match_central_differences():
    """With several pedestrians the weights ω_k move with Γ_k: the command's derivative with
    respect to the pose and to every parameter equals central differences (float64) at
    random states. (One obstacle has ω = 1 whatever Γ, so the single-obstacle checks above
    cannot see an error in the weights' derivative.)"""
    rng = np.random.default_rng(7)
    h = 1e-6
    with jax.enable_x64(True):
        params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), PARAMS)
        for _ in range(12):
            count = 4
            view = PlannerView(
                attractor=jnp.array([7.0, 0.0]), max_speed=jnp.array(0.65),
                ped_position=jnp.asarray(rng.uniform([0.8, -1.5], [4.0, 1.5], (count, 2))),
                ped_velocity=jnp.asarray(rng.normal(0.0, 0.7, (count, 2))),
                ped_radius=jnp.full(count, 0.18), ped_visible=jnp.ones(count))
            pose = jnp.asarray([rng.uniform(0.0, 2.0), rng.uniform(-0.4, 0.4),
                                rng.uniform(-0.4, 0.4)])
            tangent_pose = jnp.asarray(rng.normal(size=3))
            tangent_params = jax.tree_util.tree_map(
                lambda x: jnp.asarray(rng.normal() * 0.1, jnp.float64), params)
            jvp = jax.jvp(lambda p, q: _command(p, q, 0.0, view), (params, pose),
                          (tangent_params, tangent_pose))[1]

            def at(s):
                shifted = jax.tree_util.tree_map(lambda p, t: p + s * t, params, tangent_params)
                return _command(shifted, pose + s * tangent_pose, 0.0, view)

            fd = (at(h) - at(-h)) / (2 * h)
            np.testing.assert_allclose(np.asarray(jvp), np.asarray(fd), rtol=1e-4,
                                       atol=FD_RTOL)
