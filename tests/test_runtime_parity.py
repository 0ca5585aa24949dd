"""Parity of the NumPy runtime (deploy/jaxslide_runtime) with the JAX exact-mode controller.

The reference is ``jaxslide.control.sliding_ds.controller_step(mode="exact")`` run in float64
(``jax.enable_x64``), batched with ``vmap``; the runtime runs one step at a time, as on the robot.
Every random case draws gains within the SPEC §4 ranges, a wrench from one of several families
(ordinary contacts, zero and tiny forces around the 1e-3 N location threshold, inconsistent
wrenches, pure friction, forces at and near F_a and F_r, huge forces, contact angles near and
beyond ±π/2, pulls), previous commands inside, at and beyond Qolo's limits, random nominal
commands and obstacle velocities, for all four controllers × both speed bounds × hysteresis.

Hard switches are compared as branches, not through tolerances. Where a case sits exactly on
a threshold it is built so that both sides compute the compared quantity bit for bit (a force
along a sensor axis, so F_mag = F with no rounding), and the test checks that the tie really
occurs.

Pure friction (|M_z| / r_b = |F|, so c / A = ±1) sits where γ = acos(c / A) - atan2(b, a) has
an infinite slope: γ depends on the wrench like √(1 - |c / A|), so one ulp in c / A moves γ by
√(2ε) ≈ 1.5e-8 rad. XLA evaluates c / √(a² + b²) as c · rsqrt(a² + b²) (and fuses a² + b²
into an FMA), which is not correctly rounded; a correctly rounded twin cannot match it to 1e-9
there from a generic wrench. The main parity set therefore builds its friction and
tangency-boundary cases along a sensor axis with power-of-two magnitudes, where c / A = ±1
exactly on both sides; ``test_tangency_parity`` covers generic directions under the named,
derived ``TANGENCY_GAMMA_ATOL``.

Non-finite inputs are a runtime-only behaviour (the safe command) and are tested separately.
"""

from __future__ import annotations

import math
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslide.control import contact as jcontact
from jaxslide import geometry as jgeometry
from jaxslide.control import sliding_ds as jsds
from jaxslide_runtime import sliding_ds as rt

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_runtime_parity")

#: Absolute parity tolerance on commands [m/s, rad/s], angles [rad], forces [N], speeds [m/s].
PARITY_ATOL = 1e-9
#: Relative part, for the quantities the law does not bound (F_mag and the admittance state
#: under forces up to 1e9 N); commands are bounded, so for them the absolute part dominates.
PARITY_RTOL = 1e-12

#: Agreement of γ at the acos singularity c / A = ±1 [rad]: a few ulp of c / A through
#: γ ≈ √(2 (1 - |c / A|)), i.e. 4 √ε (see the module docstring).
TANGENCY_GAMMA_ATOL = 4.0 * math.sqrt(np.finfo(np.float64).eps)

SEED = 20220523
#: Random cases per (kind, speed bound, hysteresis) configuration; 16 configurations.
CASES_PER_CONFIG = 800
CONFIGS = [(kind, bound, hysteresis) for kind in rt.CONTROLLERS for bound in rt.SPEED_BOUNDS
           for hysteresis in (False, True)]

THRESHOLD = rt.LOCATION_FORCE_THRESHOLD
DEPLOY = pathlib.Path(__file__).resolve().parents[1] / "deploy"

# Wrench families.
CONTACT, ZERO, TINY, INCONSISTENT, FRICTION, AT_ACTIVATION, AT_RELEASE, HUGE, EDGE_ANGLE, PULL = (
    range(10))
FAMILIES = 10


# ---------------------------------------------------------------------------------------------
# Random cases
# ---------------------------------------------------------------------------------------------


def _uniform(rng, lo, hi, n, edge_fraction=0.05):
    """Uniform in [lo, hi], with a few samples exactly on the range ends."""
    x = rng.uniform(lo, hi, n)
    edge = rng.random(n) < edge_fraction
    x[edge] = rng.choice([lo, hi], edge.sum())
    return x


def _contact_wrench(gamma, f_n, f_t, radius):
    """SPEC §2 sensor wrench of F = -f_n n + f_t t at c(γ), in NumPy."""
    s, c = np.sin(gamma), np.cos(gamma)
    return np.stack([f_n * s - f_t * c, f_n * c + f_t * s, -radius * f_t], axis=-1)


def _axis_wrench(rng, force):
    """A push of exactly `force` along a sensor axis: γ ∈ {0, π/2, -π/2} and F_mag = force."""
    w = np.zeros((force.size, 3))
    axis = rng.integers(0, 3, force.size)
    w[axis == 0, 1] = force[axis == 0]       # (0, F, 0): γ = 0
    w[axis == 1, 0] = force[axis == 1]       # (F, 0, 0): γ = π/2
    w[axis == 2, 0] = -force[axis == 2]      # (-F, 0, 0): γ = -π/2
    return w


def _axis_friction(rng, m, radius, lo_exp=-9, hi_exp=11):
    """Pure friction along a sensor axis, |F| = 2^k and |M_z| = r_b 2^k: c / A = ±1 exactly.

    With a power-of-two magnitude, M_z / r_b, a² + b², its square root and its reciprocal
    square root are exact, so the ratio is exactly ±1 whichever way it is evaluated.
    """
    f = np.exp2(rng.integers(lo_exp, hi_exp, m).astype(float)) * rng.choice([-1.0, 1.0], m)
    w = np.zeros((m, 3))
    along_x = rng.random(m) < 0.5
    w[along_x, 0], w[~along_x, 1] = f[along_x], f[~along_x]
    w[:, 2] = rng.choice([-1.0, 1.0], m) * radius * np.abs(f)
    return w


def _wrenches(rng, family, g, radius):
    """Sensor wrenches (n, 3) for the families in `family` (n,), given the gains g."""
    n = family.size
    w = np.zeros((n, 3))

    def gamma_on_arc(m):
        return np.where(rng.random(m) < 0.7, rng.uniform(-np.pi / 2, np.pi / 2, m),
                        rng.uniform(-np.pi, np.pi, m))

    for fam in range(FAMILIES):
        idx = np.flatnonzero(family == fam)
        m = idx.size
        if m == 0:
            continue
        r = radius[idx]
        if fam == CONTACT:
            wf = _contact_wrench(gamma_on_arc(m), rng.uniform(0, 120, m),
                                 rng.normal(0, 10, m), r)
        elif fam == ZERO:
            wf = np.zeros((m, 3))
            wf[:, 2] = np.where(rng.random(m) < 0.5, 0.0, rng.normal(0, 5, m))
        elif fam == TINY:
            factor = rng.choice([0.0, 1e-3, 0.5, 1 - 1e-9, 1.0, 1 + 1e-9, 1.5, 10.0, 1e3], m)
            angle = rng.uniform(-np.pi, np.pi, m)
            f = factor * THRESHOLD
            wf = np.stack([f * np.cos(angle), f * np.sin(angle),
                           r * rng.normal(0, 1, m) * f * rng.choice([0.0, 0.5, 3.0], m)], -1)
            exact = factor == 1.0   # exactly on the threshold: along an axis, so a² + b² = thr²
            wf[exact] = _axis_wrench(rng, f[exact])
        elif fam == INCONSISTENT:
            amp = np.exp(rng.uniform(np.log(1e-2), np.log(200.0), m))
            angle = rng.uniform(-np.pi, np.pi, m)
            k = np.where(rng.random(m) < 0.2, 1.0, rng.uniform(1.0, 4.0, m))
            sign = rng.choice([-1.0, 1.0], m)
            wf = np.stack([amp * np.cos(angle), amp * np.sin(angle), sign * k * amp * r], -1)
            boundary = k == 1.0  # |M_z| / r_b = |F| exactly: along an axis, see module doc
            wf[boundary] = _axis_friction(rng, boundary.sum(), r[boundary])
        elif fam == FRICTION:
            # Pure tangential force f_t t (f_n = 0) at γ ∈ {0, ±π/2, π}.
            wf = _axis_friction(rng, m, r)
        elif fam in (AT_ACTIVATION, AT_RELEASE):
            level = g["activation_force"][idx] if fam == AT_ACTIVATION else g["release_force"][idx]
            offset = rng.choice([0.0, 0.0, 1e-9, -1e-9, 1e-6, -1e-6, 1e-3, -1e-3, 0.1, -0.1], m)
            wf = _contact_wrench(gamma_on_arc(m), level + offset,
                                 rng.normal(0, 5, m) * (rng.random(m) < 0.5), r)
            tie = offset == 0.0
            wf[tie] = _axis_wrench(rng, level[tie])
        elif fam == HUGE:
            f_n = 10.0 ** rng.uniform(2, 9, m)
            wf = _contact_wrench(gamma_on_arc(m), f_n, f_n * rng.normal(0, 0.3, m), r)
        elif fam == EDGE_ANGLE:
            side = rng.choice([-1.0, 1.0], m)
            spread = rng.choice([0.0, 1e-9, 1e-6, 1e-3, 0.1], m)
            near = side * np.pi / 2 + spread * rng.normal(0, 1, m)
            beyond = side * rng.uniform(np.pi / 2, np.pi, m)
            gamma = np.where(rng.random(m) < 0.6, near, beyond)
            wf = _contact_wrench(gamma, rng.uniform(0, 100, m), rng.normal(0, 10, m), r)
        else:  # PULL: the obstacle pulls the bumper (f_n < 0)
            wf = _contact_wrench(gamma_on_arc(m), rng.uniform(-100, 0, m), rng.normal(0, 10, m), r)
        w[idx] = wf
    return w


def _random_cases(rng, n):
    """Gains, limits, geometry, state and inputs for n independent control steps (NumPy)."""
    sliding = {
        "virtual_mass": np.exp(_uniform(rng, np.log(0.2), np.log(20.0), n)),
        "tangential_damping": _uniform(rng, 0.0, 10.0, n),
        "normal_damping": _uniform(rng, 0.0, 10.0, n),
        "force_limit": _uniform(rng, 10.0, 65.0, n),
        "activation_force": _uniform(rng, 5.0, 40.0, n),
        "max_contact_speed": _uniform(rng, 0.1, 1.0, n),
    }
    sliding["release_force"] = np.where(rng.random(n) < 0.7,
                                        rng.uniform(0, 1, n) * sliding["activation_force"],
                                        _uniform(rng, 0.0, 40.0, n))
    admittance = {"mass": rng.uniform(1.0, 30.0, n), "damping": rng.uniform(0.0, 300.0, n)}
    default_limits = rng.random(n) < 0.5
    d = rt.RobotLimits()
    limits = {
        "min_speed": np.where(default_limits, d.min_speed, rng.uniform(-1.0, 0.0, n)),
        "max_speed": np.where(default_limits, d.max_speed, rng.uniform(0.3, 2.0, n)),
        "max_turn_rate": np.where(default_limits, d.max_turn_rate, rng.uniform(0.3, 4.124, n)),
        "max_acceleration": np.where(default_limits, d.max_acceleration, rng.uniform(0.2, 4.0, n)),
        "max_angular_acceleration": np.where(default_limits, d.max_angular_acceleration,
                                             rng.uniform(1.0, 10.0, n)),
    }
    default_geometry = rng.random(n) < 0.75
    geometry = {
        "radius": np.where(default_geometry, rt.QOLO_BUMPER_RADIUS, rng.uniform(0.2, 0.5, n)),
        "offset": np.where(default_geometry, rt.QOLO_BUMPER_OFFSET, rng.uniform(0.1, 0.4, n)),
    }
    family = np.arange(n) % FAMILIES
    wrench = _wrenches(rng, family, sliding, geometry["radius"])

    v_lo, v_hi, w_hi = limits["min_speed"], limits["max_speed"], limits["max_turn_rate"]
    dt = rt.CONTROL_PERIOD

    def commands(kind_draw):
        inside = np.stack([rng.uniform(v_lo, v_hi), rng.uniform(-w_hi, w_hi)], -1)
        at = np.stack([np.where(rng.random(n) < 0.5, v_lo, v_hi),
                       rng.choice([-1.0, 1.0], n) * w_hi], -1)
        beyond = inside * rng.uniform(1.0, 3.0, (n, 1)) + np.stack([v_hi, w_hi], -1) * \
            rng.choice([-1.0, 1.0], (n, 2))
        return np.select([kind_draw[:, None] < 0.5, kind_draw[:, None] < 0.7,
                          kind_draw[:, None] < 0.9], [inside, at, beyond], np.zeros((n, 2)))

    previous = commands(rng.random(n))
    nominal = commands(rng.random(n))
    # Some nominals exactly one acceleration step away from the previous command.
    step_away = rng.random(n) < 0.1
    step = np.stack([limits["max_acceleration"], limits["max_angular_acceleration"]], -1) * dt
    nominal[step_away] = (previous[step_away]
                          + rng.choice([-1.0, 1.0], (step_away.sum(), 2)) * step[step_away])
    obstacle_velocity = np.where(rng.random((n, 1)) < 0.4, 0.0, rng.normal(0, 0.5, (n, 2)))
    state = {
        "command": previous,
        "active": rng.integers(0, 2, n).astype(float),
        "frozen": (rng.random(n) < 0.3).astype(float),
        "normal_speed": rng.normal(0, 0.3, n),
    }
    return dict(sliding=sliding, admittance=admittance, limits=limits, geometry=geometry,
                state=state, wrench=wrench, nominal=nominal, obstacle_velocity=obstacle_velocity,
                family=family)


# ---------------------------------------------------------------------------------------------
# The two implementations on the same cases
# ---------------------------------------------------------------------------------------------


def _jax_params(cases, kind, bound, hysteresis):
    j = jnp.asarray
    n = cases["wrench"].shape[0]
    return jsds.ControllerParams(
        sliding=jsds.SlidingDSGains(**{k: j(v) for k, v in cases["sliding"].items()}),
        admittance=jsds.AdmittanceGains(**{k: j(v) for k, v in cases["admittance"].items()}),
        limits=jsds.RobotLimits(**{k: j(v) for k, v in cases["limits"].items()}),
        geometry=jgeometry.BumperGeometry(**{k: j(v) for k, v in cases["geometry"].items()}),
        temperature=jnp.ones(n), kind=kind, mode="exact", speed_bound=bound,
        hysteresis=hysteresis)


def _runtime_params(cases, i, kind, bound, hysteresis):
    def row(group, cls):
        return cls(**{k: float(v[i]) for k, v in cases[group].items()})
    return rt.ControllerParams(
        sliding=row("sliding", rt.SlidingDSGains), admittance=row("admittance", rt.AdmittanceGains),
        limits=row("limits", rt.RobotLimits), geometry=row("geometry", rt.BumperGeometry),
        kind=kind, speed_bound=bound, hysteresis=hysteresis)


def _runtime_state(cases, i):
    s = cases["state"]
    return rt.ControllerState(command=s["command"][i].copy(), active=bool(s["active"][i]),
                              frozen=bool(s["frozen"][i]), normal_speed=float(s["normal_speed"][i]))


@jax.jit
def _jax_steps(params, state, wrench, nominal, obstacle_velocity):
    return jax.vmap(jsds.controller_step)(params, state, wrench, nominal, obstacle_velocity)


@jax.jit
def _jax_estimates(wrench, radius, offset):
    def one(w, r, o):
        return jcontact.estimate_contact(w, jgeometry.BumperGeometry(radius=r, offset=o))
    return jax.vmap(one)(wrench, radius, offset)


def _run(cases, kind, bound, hysteresis):
    """Both controllers and both contact estimates on `cases`; NumPy outputs of each."""
    with jax.enable_x64(True):
        params = _jax_params(cases, kind, bound, hysteresis)
        state = jsds.ControllerState(**{k: jnp.asarray(v) for k, v in cases["state"].items()})
        new_state, command = _jax_steps(params, state, jnp.asarray(cases["wrench"]),
                                        jnp.asarray(cases["nominal"]),
                                        jnp.asarray(cases["obstacle_velocity"]))
        estimate = _jax_estimates(jnp.asarray(cases["wrench"]),
                                  jnp.asarray(cases["geometry"]["radius"]),
                                  jnp.asarray(cases["geometry"]["offset"]))
        assert command.dtype == jnp.float64
        reference = {
            "command": np.asarray(command), "state_command": np.asarray(new_state.command),
            "active": np.asarray(new_state.active), "frozen": np.asarray(new_state.frozen),
            "normal_speed": np.asarray(new_state.normal_speed),
            "gamma": np.asarray(estimate.contact_angle),
            "force": np.asarray(estimate.force_magnitude),
            "valid": np.asarray(estimate.valid), "consistent": np.asarray(estimate.consistent),
        }

    n = CASES_PER_CONFIG
    runtime = {k: np.zeros_like(v) for k, v in reference.items()}
    fault = np.zeros(n, bool)
    for i in range(n):
        params_i = _runtime_params(cases, i, kind, bound, hysteresis)
        s, c = rt.controller_step(params_i, _runtime_state(cases, i), cases["wrench"][i],
                                  cases["nominal"][i], cases["obstacle_velocity"][i])
        e = rt.estimate_contact(cases["wrench"][i], params_i.geometry)
        runtime["command"][i], runtime["state_command"][i] = c, s.command
        runtime["active"][i], runtime["frozen"][i] = s.active, s.frozen
        runtime["normal_speed"][i] = s.normal_speed
        runtime["gamma"][i], runtime["force"][i] = e.contact_angle, e.force_magnitude
        runtime["valid"][i], runtime["consistent"][i] = e.valid, e.consistent
        fault[i] = s.fault
    return cases, reference, runtime, fault


@pytest.fixture(scope="module")
def results():
    rng = np.random.default_rng(SEED)
    return {config: _run(_random_cases(rng, CASES_PER_CONFIG), *config) for config in CONFIGS}


def _ids(config):
    return "-".join([config[0], config[1], "hysteresis" if config[2] else "plain"])


# ---------------------------------------------------------------------------------------------
# Parity
# ---------------------------------------------------------------------------------------------


def test_case_count(results):
    assert sum(r[0]["wrench"].shape[0] for r in results.values()) >= 10_000


@pytest.mark.parametrize("config", CONFIGS, ids=_ids)
def test_contact_estimate_parity(results, config):
    cases, ref, run, _ = results[config]
    np.testing.assert_array_equal(run["valid"], ref["valid"])
    np.testing.assert_array_equal(run["consistent"], ref["consistent"])
    # γ is compared on the circle: a contact at ±π may land on either side of the cut.
    dgamma = np.angle(np.exp(1j * (run["gamma"] - ref["gamma"])))
    np.testing.assert_allclose(dgamma, 0.0, rtol=0, atol=PARITY_ATOL)
    assert np.all(np.abs(run["gamma"]) <= np.pi) and np.all(run["gamma"][~run["valid"]] == 0.0)
    np.testing.assert_allclose(run["force"], ref["force"], rtol=PARITY_RTOL, atol=PARITY_ATOL)


@pytest.mark.parametrize("config", CONFIGS, ids=_ids)
def test_controller_step_parity(results, config):
    cases, ref, run, fault = results[config]
    assert not fault.any(), "finite inputs must not take the safe-command path"
    # Branches first, exactly: activation latch, freeze latch.
    np.testing.assert_array_equal(run["active"], ref["active"])
    np.testing.assert_array_equal(run["frozen"], ref["frozen"])
    np.testing.assert_allclose(run["command"], ref["command"], rtol=0, atol=PARITY_ATOL)
    np.testing.assert_allclose(run["state_command"], ref["state_command"], rtol=0, atol=PARITY_ATOL)
    np.testing.assert_allclose(run["normal_speed"], ref["normal_speed"], rtol=PARITY_RTOL,
                               atol=PARITY_ATOL)


def test_threshold_ties_are_exercised(results):
    """The tie cases put F_c exactly on F_a, F_r and A exactly on the location threshold, on
    both sides bit for bit, and the strict comparisons then take the same (off) branch."""
    ties_a = ties_r = ties_loc = 0
    for (kind, bound, hysteresis), (cases, ref, run, _) in results.items():
        g = cases["sliding"]
        force = np.where(ref["valid"], ref["force"], 0.0)
        tie_a = ref["valid"] & (force == g["activation_force"])
        tie_r = ref["valid"] & (force == g["release_force"])
        np.testing.assert_array_equal(run["force"][tie_a | tie_r], ref["force"][tie_a | tie_r])
        # F_c = F_a is not above F_a: off, unless the hysteresis latch holds it (F_c > F_r).
        latched = hysteresis & (ref["active"] > 0) & (force > g["release_force"])
        assert np.all(ref["active"][tie_a & ~latched] == 0)
        assert np.all(run["active"][tie_a & ~latched] == 0)
        if hysteresis:  # F_c = F_r is not above F_r: a latched law lets go
            off = tie_r & (force <= g["activation_force"])
            assert np.all(ref["active"][off] == 0) and np.all(run["active"][off] == 0)
        w = cases["wrench"]
        on_threshold = w[:, 0] ** 2 + w[:, 1] ** 2 == THRESHOLD * THRESHOLD
        assert not np.any(ref["valid"][on_threshold]) and not np.any(run["valid"][on_threshold])
        ties_a, ties_r, ties_loc = (ties_a + tie_a.sum(), ties_r + tie_r.sum(),
                                    ties_loc + on_threshold.sum())
    assert ties_a >= 100 and ties_r >= 100 and ties_loc >= 20, (ties_a, ties_r, ties_loc)


def test_every_branch_is_exercised(results):
    """Both sides of each switch occur, for every configuration where the switch exists."""
    for (kind, bound, hysteresis), (cases, ref, run, _) in results.items():
        assert 0 < ref["active"].mean() < 1
        assert 0 < ref["valid"].mean() < 1 and 0 < ref["consistent"].mean() < 1
        if kind == "freeze":
            assert 0 < ref["frozen"].mean() < 1
        if hysteresis:
            force = np.where(ref["valid"], ref["force"], 0.0)
            held = (force <= cases["sliding"]["activation_force"]) & (ref["active"] == 1)
            assert held.sum() > 10  # latched on between F_r and F_a


@pytest.mark.parametrize("config", CONFIGS, ids=_ids)
def test_runtime_command_within_limits(results, config):
    """Always inside the speed ranges, and within one acceleration step of the previous
    command clamped into those ranges (apply_limits)."""
    cases, _, run, _ = results[config]
    lim, dt, slack = cases["limits"], rt.CONTROL_PERIOD, 1e-12
    assert np.all(np.isfinite(run["command"]))
    lo = np.stack([lim["min_speed"], -lim["max_turn_rate"]], -1)
    hi = np.stack([lim["max_speed"], lim["max_turn_rate"]], -1)
    step = np.stack([lim["max_acceleration"], lim["max_angular_acceleration"]], -1) * dt
    prev, command = cases["state"]["command"], run["command"]
    assert np.all((command >= lo) & (command <= hi))
    assert np.all(np.abs(command - np.clip(prev, lo, hi)) <= step + slack)
    inside = (prev >= lo) & (prev <= hi)
    assert (~inside).sum() > 100  # previous commands beyond the limits are in the set


@pytest.mark.parametrize("config", [c for c in CONFIGS if c[1] == "output"], ids=_ids)
def test_tangency_parity(config):
    """Pure friction in generic directions: c / A = ±1 up to rounding (module docstring).

    γ agrees to TANGENCY_GAMMA_ATOL; F_mag ≈ A sin(Δγ) to A · TANGENCY_GAMMA_ATOL. The
    `consistent` flag is a tie decided by rounding (a² + b² = c² in exact arithmetic) and is not
    compared. F_r ≥ 0.1 N keeps these near-zero forces off the release threshold, so every
    branch is taken identically; the commands then agree to PARITY_ATOL. Only the admittance
    state outside contact, v_n = n(γ) · (J ξ_u - v_o) = v_u cos γ + l ω_u sin γ - n · v_o, carries
    Δγ, with |∂v_n/∂γ| ≤ |v_u| + l |ω_u| + |v_o|.
    """
    rng = np.random.default_rng(SEED + 5)
    cases = _random_cases(rng, CASES_PER_CONFIG)
    n = CASES_PER_CONFIG
    friction = rng.choice([-1.0, 1.0], n) * np.exp(rng.uniform(np.log(1e-2), np.log(1e3), n))
    cases["wrench"] = _contact_wrench(rng.uniform(-np.pi, np.pi, n), np.zeros(n), friction,
                                      cases["geometry"]["radius"])
    cases["sliding"]["release_force"] = np.maximum(cases["sliding"]["release_force"], 0.1)
    cases, ref, run, fault = _run(cases, *config)
    assert not fault.any()
    np.testing.assert_array_equal(run["valid"], ref["valid"])
    dgamma = np.angle(np.exp(1j * (run["gamma"] - ref["gamma"])))
    np.testing.assert_allclose(dgamma, 0.0, rtol=0, atol=TANGENCY_GAMMA_ATOL)
    amp = np.hypot(cases["wrench"][:, 0], cases["wrench"][:, 1])
    assert np.all(np.abs(run["force"] - ref["force"]) <= PARITY_ATOL + TANGENCY_GAMMA_ATOL * amp)
    np.testing.assert_array_equal(run["active"], ref["active"])
    np.testing.assert_array_equal(run["frozen"], ref["frozen"])
    np.testing.assert_allclose(run["command"], ref["command"], rtol=0, atol=PARITY_ATOL)
    np.testing.assert_allclose(run["state_command"], ref["state_command"], rtol=0,
                               atol=PARITY_ATOL)
    u, vo = cases["nominal"], cases["obstacle_velocity"]
    slope = np.abs(u[:, 0]) + cases["geometry"]["offset"] * np.abs(u[:, 1]) + np.hypot(*vo.T)
    assert np.all(np.abs(run["normal_speed"] - ref["normal_speed"])
                  <= PARITY_ATOL + TANGENCY_GAMMA_ATOL * slope)


def test_rollout_parity():
    """200 closed-loop steps through a contact that rises above F_a and falls below F_r."""
    rng = np.random.default_rng(SEED + 1)
    steps, robots = 200, 8
    t = np.arange(steps) * rt.CONTROL_PERIOD
    profile = 60.0 * np.sin(np.pi * t / t[-1]) ** 2           # 0 → 60 N → 0
    f_n = profile[:, None] + rng.normal(0, 3, (steps, robots))
    gamma = rng.uniform(-1.2, 1.2, robots) + 0.2 * np.sin(5 * t)[:, None]
    wrench = _contact_wrench(gamma, f_n, rng.normal(0, 3, (steps, robots)), rt.QOLO_BUMPER_RADIUS)
    nominal = np.broadcast_to(np.stack([rng.uniform(0.3, 1.2, robots),
                                        rng.uniform(-0.3, 0.3, robots)], -1), (steps, robots, 2))
    obstacle_velocity = np.broadcast_to(rng.normal(0, 0.2, (robots, 2)), (steps, robots, 2))
    start = np.stack([nominal[0, :, 0], np.zeros(robots)], -1)
    for kind, bound, hysteresis in [("sliding_ds", "output", True), ("sliding_ds", "input", False),
                                    ("admittance", "output", True), ("freeze", "output", False)]:
        with jax.enable_x64(True):
            params = jsds.ControllerParams(kind=kind, speed_bound=bound, hysteresis=hysteresis)
            zero = jnp.zeros(robots)
            state = jsds.ControllerState(command=jnp.asarray(start), active=zero, frozen=zero,
                                         normal_speed=zero)
            step = jax.jit(jax.vmap(lambda s, w, u, o: jsds.controller_step(params, s, w, u, o)))
            reference = []
            for k in range(steps):
                state, command = step(state, wrench[k], nominal[k], obstacle_velocity[k])
                reference.append(np.asarray(command))
            reference = np.stack(reference)
        p = rt.ControllerParams(kind=kind, speed_bound=bound, hysteresis=hysteresis)
        for r in range(robots):
            s = rt.init_controller_state(start[r])
            for k in range(steps):
                s, command = rt.controller_step(p, s, wrench[k, r], nominal[k, r],
                                                obstacle_velocity[k, r])
                np.testing.assert_allclose(command, reference[k, r], rtol=0, atol=PARITY_ATOL,
                                           err_msg=f"{kind} robot {r} step {k}")


def test_default_obstacle_velocity_and_raw_wrench():
    """None means v_o = 0 on both sides; a (6,) raw wrench uses F_x, F_y and M_z."""
    rng = np.random.default_rng(SEED + 2)
    n = 64
    cases = _random_cases(rng, n)
    raw = np.zeros((n, 6))
    raw[:, [0, 1, 5]] = cases["wrench"]
    raw[:, [2, 3, 4]] = rng.normal(0, 50, (n, 3))
    with jax.enable_x64(True):
        params = _jax_params(cases, "sliding_ds", "output", True)
        state = jsds.ControllerState(**{k: jnp.asarray(v) for k, v in cases["state"].items()})
        _, reference = jax.jit(jax.vmap(lambda p, s, w, u: jsds.controller_step(p, s, w, u)))(
            params, state, jnp.asarray(raw), jnp.asarray(cases["nominal"]))
        reference = np.asarray(reference)
    for i in range(n):
        p = _runtime_params(cases, i, "sliding_ds", "output", True)
        _, command = rt.controller_step(p, _runtime_state(cases, i), raw[i], cases["nominal"][i])
        _, command3 = rt.controller_step(p, _runtime_state(cases, i), cases["wrench"][i],
                                         cases["nominal"][i], np.zeros(2))
        np.testing.assert_allclose(command, reference[i], rtol=0, atol=PARITY_ATOL)
        np.testing.assert_array_equal(command, command3)


# ---------------------------------------------------------------------------------------------
# Runtime-only behaviour: non-finite and absurd inputs
# ---------------------------------------------------------------------------------------------


def _check_safe(params, previous, command):
    lim, dt = params.limits, params.time_step
    assert np.all(np.isfinite(command))
    assert lim.min_speed <= command[0] <= lim.max_speed
    assert abs(command[1]) <= lim.max_turn_rate
    prev = np.where(np.isfinite(previous), previous, 0.0)
    # decelerates toward zero, by at most one acceleration step
    assert abs(command[0]) <= abs(prev[0]) and abs(command[1]) <= abs(prev[1])
    assert abs(command[0] - prev[0]) <= lim.max_acceleration * dt + 1e-12
    assert abs(command[1] - prev[1]) <= lim.max_angular_acceleration * dt + 1e-12
    expected = np.sign(prev) * np.maximum(
        np.abs(prev) - np.array([lim.max_acceleration, lim.max_angular_acceleration]) * dt, 0.0)
    np.testing.assert_allclose(command, expected, rtol=0, atol=1e-15)


@pytest.mark.parametrize("config", CONFIGS, ids=_ids)
def test_non_finite_inputs_give_safe_command(config):
    kind, bound, hysteresis = config
    rng = np.random.default_rng(SEED + 3)
    p = rt.ControllerParams(kind=kind, speed_bound=bound, hysteresis=hysteresis)
    bad_values = [np.nan, np.inf, -np.inf]
    for trial in range(60):
        previous = np.array([rng.uniform(p.limits.min_speed, p.limits.max_speed),
                             rng.uniform(-p.limits.max_turn_rate, p.limits.max_turn_rate)])
        wrench = _contact_wrench(rng.uniform(-1.5, 1.5), rng.uniform(0, 80), rng.normal(0, 5),
                                 rt.QOLO_BUMPER_RADIUS)
        if trial % 7 == 0:
            wrench = np.concatenate([wrench[:2], rng.normal(0, 1, 3), wrench[2:]])  # raw (6,)
        nominal = rng.uniform(-1, 1, 2)
        velocity = rng.normal(0, 0.3, 2)
        state = rt.ControllerState(command=previous.copy(), active=bool(trial % 2),
                                   frozen=bool(trial % 3 == 0), normal_speed=rng.normal())
        where = trial % 5
        bad = bad_values[trial % 3]
        if where == 0:
            wrench[rng.integers(0, wrench.size)] = bad
        elif where == 1:
            nominal[rng.integers(0, 2)] = bad
        elif where == 2:
            velocity[rng.integers(0, 2)] = bad
        elif where == 3:
            state = rt.ControllerState(command=np.array([bad, previous[1]]), active=state.active,
                                       frozen=state.frozen)
        else:
            state = rt.ControllerState(command=previous.copy(), normal_speed=bad)
        new_state, command = rt.controller_step(p, state, wrench, nominal, velocity)
        assert new_state.fault
        _check_safe(p, state.command, command)
        np.testing.assert_array_equal(new_state.command, command)
        assert new_state.active == state.active and new_state.frozen == state.frozen
        assert math.isfinite(new_state.normal_speed)
        # the next finite step recovers
        recovered, command = rt.controller_step(p, new_state, np.zeros(3), np.zeros(2))
        assert not recovered.fault and np.all(np.isfinite(command))


@pytest.mark.parametrize("kind", rt.CONTROLLERS)
@pytest.mark.parametrize("bound", rt.SPEED_BOUNDS)
def test_absurd_finite_inputs_stay_finite_and_in_limits(kind, bound):
    rng = np.random.default_rng(SEED + 4)
    p = rt.ControllerParams(kind=kind, speed_bound=bound, hysteresis=True)
    lim = p.limits
    for _ in range(40):
        wrench = rng.choice([1.0, -1.0], 3) * 10.0 ** rng.uniform(100, 308, 3)
        nominal = rng.choice([1.0, -1.0], 2) * 10.0 ** rng.uniform(0, 308, 2)
        velocity = rng.choice([1.0, -1.0], 2) * 10.0 ** rng.uniform(0, 308, 2)
        state = rt.ControllerState(command=np.array([0.3, 0.1]), active=True)
        new_state, command = rt.controller_step(p, state, wrench, nominal, velocity)
        assert np.all(np.isfinite(command)) and math.isfinite(new_state.normal_speed)
        assert lim.min_speed <= command[0] <= lim.max_speed
        assert abs(command[1]) <= lim.max_turn_rate
        assert abs(command[0] - 0.3) <= lim.max_acceleration * p.time_step + 1e-12
        assert abs(command[1] - 0.1) <= lim.max_angular_acceleration * p.time_step + 1e-12


def test_zero_force_is_flagged_not_nan():
    for wrench in ([0.0, 0.0, 0.0], [0.0, 0.0, 3.0], [1e-4, -1e-4, 0.0], [-0.0, 0.0, -0.0]):
        e = rt.estimate_contact(np.array(wrench), rt.BumperGeometry())
        assert not e.valid and e.contact_angle == 0.0 and math.isfinite(e.force_magnitude)
    e = rt.estimate_contact(np.array([0.0, 1.0, 2.0]), rt.BumperGeometry())
    assert e.valid and not e.consistent and math.isfinite(e.contact_angle)


def test_invalid_configuration_is_rejected():
    with pytest.raises(ValueError, match="kind"):
        rt.ControllerParams(kind="sliding")
    with pytest.raises(ValueError, match="speed_bound"):
        rt.ControllerParams(speed_bound="both")
    with pytest.raises(ValueError, match="virtual_mass"):
        rt.SlidingDSGains(virtual_mass=0.0)
    with pytest.raises(ValueError, match="max_acceleration"):
        rt.RobotLimits(max_acceleration=float("nan"))


def test_defaults_match_jax():
    """Same field names and defaults as the JAX dataclasses."""
    import dataclasses

    pairs = [(rt.SlidingDSGains, jsds.SlidingDSGains), (rt.AdmittanceGains, jsds.AdmittanceGains),
             (rt.RobotLimits, jsds.RobotLimits), (rt.BumperGeometry, jgeometry.BumperGeometry)]
    for ours, theirs in pairs:
        assert ({f.name: f.default for f in dataclasses.fields(ours)}
                == {f.name: f.default for f in dataclasses.fields(theirs)}), ours.__name__
    ours = rt.ControllerParams()
    theirs = jsds.ControllerParams()
    for name in ("kind", "speed_bound", "hysteresis", "time_step"):
        assert getattr(ours, name) == getattr(theirs, name)
    assert rt.CONTROLLERS == jsds.CONTROLLERS and rt.SPEED_BOUNDS == jsds.SPEED_BOUNDS
    assert rt.LOCATION_FORCE_THRESHOLD == jcontact.LOCATION_FORCE_THRESHOLD


# ---------------------------------------------------------------------------------------------
# No JAX on the robot
# ---------------------------------------------------------------------------------------------


def test_runtime_does_not_import_jax():
    code = ("import jaxslide_runtime, jaxslide_runtime.sliding_ds, sys; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('jax', 'jaxlib', 'jaxslide')]; "
            "assert not bad, bad")
    env = dict(os.environ, PYTHONPATH=str(DEPLOY))
    result = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                            cwd=DEPLOY)
    assert result.returncode == 0, result.stderr


def test_no_jax_import_under_deploy():
    for path in DEPLOY.rglob("*.py"):
        for line in path.read_text().splitlines():
            words = line.split()
            if words[:1] in (["import"], ["from"]) and len(words) > 1:
                assert words[1].split(".")[0] not in ("jax", "jaxlib", "jaxslide"), (path, line)
