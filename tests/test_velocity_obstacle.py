"""Velocity-obstacle driver assist: the QP solver against SciPy's SLSQP, the half-planes
against a brute-force search of the truncated velocity obstacle, the operator's command
untouched without visible pedestrians, a collision course avoided over τ, finite
derivatives (reverse and forward, one checked against central differences), and a
rollout inside ``simulate``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import minimize

from jaxslide import stages
from jaxslide.control import velocity_obstacle as vo
from jaxslide.control.planner import PlannerView, unicycle_command
from jaxslide.control.sliding_ds import ControllerParams
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios
from jaxslide.simulate import SimConfig, SimParams, simulate

#: Solver against SLSQP (ftol 1e-14), both float64 [m/s].
QP_ATOL = 1e-6
#: SLSQP's answer counts as feasible when it violates no constraint by more than this [m/s].
SLSQP_FEAS_TOL = 1e-9
#: Brute-force grid spacing in velocity space [m/s]; the grid's closest point is within
#: half a diagonal of the exact one.
GRID_STEP = 2e-3
GRID_ATOL = 1.5 * GRID_STEP
#: Half-width of the grid about the operator's relative velocity [m/s].
GRID_HALF_WIDTH = 1.0
#: float32 rounding of a command that should be the operator's [m/s, rad/s].
COMMAND_ATOL = 1e-6
#: float32 rounding of the predicted minimum distance on the VO boundary [m].
DISTANCE_ATOL = 1e-4
#: Forward-mode derivative against central differences (float64, step 1e-6).
FD_RTOL, FD_ATOL, FD_STEP = 1e-5, 1e-7, 1e-6


def _view(ped_position, ped_velocity, ped_radius=0.25, visible=1.0, speed=0.65,
          attractor=(10.0, 0.0)):
    pos = jnp.asarray(ped_position, float).reshape(-1, 2)
    p = pos.shape[0]
    return PlannerView(attractor=jnp.asarray(attractor, float),
                       max_speed=jnp.asarray(speed, float), ped_position=pos,
                       ped_velocity=jnp.asarray(ped_velocity, float).reshape(p, 2),
                       ped_radius=jnp.broadcast_to(jnp.asarray(ped_radius, float), (p,)),
                       ped_visible=jnp.broadcast_to(jnp.asarray(visible, float), (p,)))


def _min_distance(relative_position, relative_velocity, horizon):
    """min over t ∈ [0, τ] of |p − w t| (closed form), numpy, broadcasting over w (..., 2)."""
    p, w = np.asarray(relative_position), np.asarray(relative_velocity)
    ww = np.sum(w * w, axis=-1)
    t = np.clip(np.sum(w * p, axis=-1) / np.maximum(ww, 1e-300), 0.0, horizon)
    return np.linalg.norm(p - w * t[..., None], axis=-1)


def _slsqp(target, a, b, radius):
    cons = [{"type": "ineq", "fun": lambda u, i=i: b[i] - a[i] @ u, "jac": lambda u, i=i: -a[i]}
            for i in range(len(b))]
    cons.append({"type": "ineq", "fun": lambda u: radius ** 2 - u @ u, "jac": lambda u: -2 * u})
    best = None
    for start in (np.zeros(2), target * min(1.0, radius / max(np.linalg.norm(target), 1e-9))):
        res = minimize(lambda u: np.sum((u - target) ** 2), start, jac=lambda u: 2 * (u - target),
                       constraints=cons, method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
        viol = max(np.max(a @ res.x - b, initial=-np.inf), np.linalg.norm(res.x) - radius)
        if viol <= SLSQP_FEAS_TOL and (best is None or res.fun < best[1]):
            best = (res.x, res.fun)
    return None if best is None else best[0]


def test_solver_matches_slsqp(rng):
    """Random 2-D QPs (1–4 half-planes and the disc), float64: the projection agrees with
    SLSQP wherever SLSQP finds a feasible point; the solver reports feasibility there."""
    compared = 0
    with jax.enable_x64(True):
        solve = jax.jit(vo.project_onto_polygon_disc)
        for trial in range(120):
            m = 1 + trial % 4
            a = rng.normal(size=(m, 2)) * rng.uniform(0.5, 2.0, size=(m, 1))
            b = rng.uniform(-0.6, 1.0, size=m)
            radius = rng.uniform(0.4, 1.5)
            target = rng.normal(size=2) * 1.2
            u, feasible = solve(jnp.asarray(target), jnp.asarray(a), jnp.asarray(b),
                                jnp.asarray(radius))
            ref = _slsqp(target, a, b, radius)
            if ref is None:
                continue
            compared += 1
            assert float(feasible) == 1.0, trial
            np.testing.assert_allclose(np.asarray(u), ref, atol=QP_ATOL, err_msg=str(trial))
    assert compared >= 60  # the draw must exercise mostly feasible problems


def test_solver_reports_an_empty_set():
    """Two contradictory half-planes: not feasible, a finite least-violation answer."""
    a = jnp.array([[1.0, 0.0], [-1.0, 0.0]])
    b = jnp.array([-0.3, -0.3])
    u, feasible = jax.jit(vo.project_onto_polygon_disc)(jnp.array([0.5, 0.0]), a, b,
                                                         jnp.asarray(1.0))
    assert float(feasible) == 0.0
    assert np.all(np.isfinite(np.asarray(u)))
    # Least violation of x ≤ −0.3 and x ≥ 0.3 among the candidates: both violated by 0.3.
    np.testing.assert_allclose(np.asarray(a @ u - b), [0.3, 0.3], atol=1e-6)
    assert np.linalg.norm(np.asarray(u)) <= 1.0 + 1e-6


def test_half_plane_gives_the_closest_safe_velocity(rng):
    """For operator velocities inside the truncated VO, projecting onto the half-plane gives
    the closest velocity outside the VO (a dense grid search of min_t |p − w t| ≥ R); for
    ones outside it, the half-plane keeps them."""
    tau = 2.0
    offsets = np.arange(-GRID_HALF_WIDTH, GRID_HALF_WIDTH, GRID_STEP)
    gx, gy = np.meshgrid(offsets, offsets, indexing="ij")
    box = np.stack([gx, gy], -1)
    half_plane = jax.jit(vo.velocity_obstacle_half_plane)
    inside = outside = 0
    cases = set()
    for trial in range(18):
        r = rng.uniform(0.5, 0.9)
        p = rng.normal(size=2) * 1.5
        p *= max(1.0, rng.uniform(1.05, 1.5) * r / np.linalg.norm(p))
        # Random, or aimed at the pedestrian short of p/τ (exit through the cap) or beyond
        # it (through a leg).
        scale = (None, rng.uniform(0.2, 0.9), rng.uniform(1.2, 3.0))[trial % 3]
        if scale is None:
            w_op = rng.normal(size=2) * 0.8
        else:
            w_op = p * scale / tau + rng.normal(size=2) * 0.05
        n, c = (np.asarray(x, float) for x in half_plane(jnp.asarray(p, jnp.float32),
                                                         jnp.asarray(w_op, jnp.float32),
                                                         jnp.float32(r), jnp.float32(tau)))
        if _min_distance(p, w_op, tau) >= r:
            outside += 1
            assert n @ w_op >= c - DISTANCE_ATOL
            continue
        inside += 1
        w = w_op - p / tau
        cases.add("cap" if w @ p < 0 and (w @ p) ** 2 > r * r * (w @ w) else "leg")
        w_grid = w_op + box
        safe = _min_distance(p, w_grid, tau) >= r
        gap = np.linalg.norm(w_grid[safe] - w_op, axis=-1)
        brute = np.min(gap)
        assert brute < GRID_HALF_WIDTH - GRID_STEP  # the closest safe velocity is in the box
        projected = w_op + max(c - n @ w_op, 0.0) * n
        np.testing.assert_allclose(np.linalg.norm(projected - w_op), brute, atol=GRID_ATOL)
        assert _min_distance(p, projected, tau) >= r - DISTANCE_ATOL
    assert inside >= 3 and outside >= 3 and cases == {"cap", "leg"}


@pytest.mark.parametrize("case", ["none", "invisible", "far"])
def test_operator_command_unchanged_without_a_visible_threat(case):
    """No pedestrian, an invisible one on a collision course, or one far behind: the
    command is the operator's (view.max_speed towards the attractor) through the unicycle."""
    params = vo.VOAssist()
    pose = jnp.array([0.2, -0.1, 0.3])
    if case == "none":
        view = _view(np.zeros((0, 2)), np.zeros((0, 2)))
    elif case == "invisible":
        view = _view([[2.0, 0.0], [1.5, 0.3]], [[-0.8, 0.0], [0.0, 0.0]], visible=0.0)
    else:
        view = _view([[-4.0, 0.0]], [[0.0, 0.5]])
    command = _command(params, pose, 0.0, view)
    point = vo.tracked_point(params, pose)
    heading = (view.attractor - point) / jnp.linalg.norm(view.attractor - point)
    expected = unicycle_command(pose, 0.65 * heading, params.lookahead)
    np.testing.assert_allclose(np.asarray(command), np.asarray(expected), atol=COMMAND_ATOL)


@pytest.mark.parametrize("ped, ped_velocity", [((3.0, 0.05), (-0.5, 0.0)),
                                               ((1.6, 0.0), (0.0, 0.0)),
                                               ((2.0, -1.2), (0.0, 0.6))])
def test_collision_course_is_avoided_over_the_horizon(ped, ped_velocity):
    """A pedestrian ahead on a collision course (walking head-on, standing, crossing): the
    operator's velocity would bring the circles within R in τ, the corrected one does not."""
    params = vo.VOAssist()
    pose = jnp.zeros(3)
    view = _view([ped], [ped_velocity])
    u, u_op, feasible = _assisted(params, pose, view)
    point = np.asarray(vo.tracked_point(params, pose))
    rel = np.asarray(ped) - point
    r = float(vo.robot_radius(params)) + 0.25 + params.margin
    tau = params.horizon
    assert float(feasible) == 1.0
    assert _min_distance(rel, np.asarray(u_op) - np.asarray(ped_velocity), tau) < r
    assert _min_distance(rel, np.asarray(u) - np.asarray(ped_velocity), tau) >= r - DISTANCE_ATOL
    assert np.linalg.norm(np.asarray(u)) <= 0.65 + COMMAND_ATOL


def test_robot_circle_covers_the_bumper():
    """The circle about the tracked point contains the bumper circle for any look-ahead."""
    for d in (0.05, vo.QOLO_BUMPER_OFFSET, 0.6):
        r = float(vo.robot_radius(vo.VOAssist(lookahead=d)))
        assert r >= vo.QOLO_BUMPER_RADIUS + abs(d - vo.QOLO_BUMPER_OFFSET) - 1e-12
    np.testing.assert_allclose(float(vo.robot_radius(vo.VOAssist())),
                               vo.QOLO_BUMPER_RADIUS + vo.COVER_SMOOTHING, rtol=1e-6)


def test_bad_parameters_fail_with_the_field_and_range():
    with pytest.raises(ValueError, match=r"VOAssist.horizon must be in \[0.1, 20.0\], got 0.0"):
        vo.VOAssist(horizon=0.0)
    with pytest.raises(ValueError, match="VOAssist.lookahead"):
        vo.VOAssist(lookahead=-0.1)


def _loss(params, pose, ped_position, view):
    view = view.replace(ped_position=ped_position)
    return jnp.sum(vo.assist_command(params, pose, 0.0, view) ** 2) + jnp.sum(
        vo.assist_command(params, pose, 0.0, view))


def _along(s, params, pose, ped_position, view, tangent):
    """_loss at (params, pose, ped_position) + s · tangent."""
    moved = jax.tree_util.tree_map(lambda x, t: x + s * t, (params, pose, ped_position), tangent)
    return _loss(*moved, view)


#: Compiled once for every geometry of the derivative test (same shapes and dtypes).
_grad = jax.jit(jax.grad(_loss, argnums=(0, 1, 2)))
#: (value, derivative) of _loss along the tangent at s.
_jvp = jax.jit(lambda s, *args: jax.jvp(lambda x: _along(x, *args), (s,), (jnp.ones_like(s),)))
_command = jax.jit(vo.assist_command)
_assisted = jax.jit(vo.assisted_velocity)


@pytest.mark.parametrize("geometry", ["active", "just_active", "overlap", "coincident"])
def test_derivatives_are_finite_and_match_differences(geometry):
    """jax.grad and jax.jvp w.r.t. pose, pedestrian position and parameters are finite: with
    an active constraint, one just active (u_op on the VO boundary), overlapping circles and
    a pedestrian at the robot's centre; the jvp matches central differences (float64) where
    the active set does not change within the step."""
    with jax.enable_x64(True):
        params = vo.VOAssist()
        pose = jnp.array([0.0, 0.0, 0.05])
        ped = {"active": [2.5, 0.1], "overlap": [0.6, 0.2],
               "coincident": [float(vo.QOLO_BUMPER_OFFSET) * np.cos(0.05),
                              float(vo.QOLO_BUMPER_OFFSET) * np.sin(0.05)]}.get(geometry)
        vel = [-0.4, 0.0]
        if geometry == "just_active":
            # The standing pedestrian whose VO cap the operator's velocity just touches:
            # closest approach at t = τ equal to R, straight ahead.
            r = float(vo.robot_radius(params)) + 0.25 + params.margin
            point = np.asarray(vo.tracked_point(params, pose))
            heading = np.array([10.0, 0.0]) - point
            u_op = 0.65 * heading / np.linalg.norm(heading)
            ped, vel = list(point + u_op * params.horizon + r * u_op / 0.65), [0.0, 0.0]
        view = _view([ped, [1.8, 1.4]], [vel, [0.0, -0.3]])
        ped_position = view.ped_position
        grads = _grad(params, pose, ped_position, view)
        for leaf in jax.tree_util.tree_leaves(grads):
            assert np.all(np.isfinite(np.asarray(leaf))), geometry
        tangent = (jax.tree_util.tree_map(lambda x: jnp.asarray(0.1, float), params),
                   jnp.array([0.3, -0.2, 0.5]), jnp.array([[0.2, -0.4], [0.1, 0.3]]))
        args = (params, pose, ped_position, view, tangent)
        jvp = float(_jvp(jnp.asarray(0.0), *args)[1])
        assert np.isfinite(jvp)
        if geometry in ("active", "overlap"):
            fd = (_jvp(jnp.asarray(FD_STEP), *args)[0]
                  - _jvp(jnp.asarray(-FD_STEP), *args)[0]) / (2 * FD_STEP)
            np.testing.assert_allclose(jvp, float(fd), rtol=FD_RTOL, atol=FD_ATOL)


def test_simulate_with_walking_pedestrians():
    """SimConfig(planner="vo_assist") on crossing walkers: a finite rollout, and the planner
    is what runs (its nominal command is not the straight one while a walker approaches)."""
    scenarios = generate_scenarios(ScenarioConfig(count=3, seed=3, behaviours=("walking",),
                                                  behaviour_weights=(1.0,), bystanders=2))
    params = SimParams(controller=ControllerParams(mode="smooth"), planner=vo.VOAssist())
    config = SimConfig(horizon=1.0, planner="vo_assist", record=True)
    stages.check_stages(config, params)
    result = simulate(params, scenarios, config)
    for leaf in jax.tree_util.tree_leaves(result):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert np.all(np.isfinite(np.asarray(leaf)))
    nominal = np.asarray(result.trajectory.nominal)
    assert np.max(np.abs(nominal[..., 1])) > 1e-3 or np.min(nominal[..., 0]) < 0.6
