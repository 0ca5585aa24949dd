"""Contact location / force estimation (SPEC §2) and the control-point Jacobian (SPEC §3)."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.control.contact import estimate_contact, wrap_angle
from jaxslide.geometry import (BumperGeometry, contact_point, contact_wrench, jacobian,
                                       jacobian_inverse, rigid_bumper_wrench, contact_normal,
                                       contact_tangent)

GEO = BumperGeometry()
ROUND_TRIP_ATOL_ANGLE = 1e-4  # [rad], float32
ROUND_TRIP_RTOL_FORCE = 1e-4
JACOBIAN_ATOL = 1e-6


def test_round_trip_with_friction_over_the_whole_arc(rng):
    gamma = rng.uniform(-np.pi / 2, np.pi / 2, 5000)
    f_n = rng.uniform(1.0, 300.0, 5000)
    mu = rng.uniform(0.0, 0.8, 5000)
    f_t = mu * f_n * rng.uniform(-1, 1, 5000)
    wrench = contact_wrench(jnp.asarray(gamma), jnp.asarray(f_n), jnp.asarray(f_t), GEO)
    est = estimate_contact(wrench, GEO)
    assert bool(jnp.all(est.valid)) and bool(jnp.all(est.consistent))
    err = np.asarray(wrap_angle(est.contact_angle - gamma))
    assert np.max(np.abs(err)) < ROUND_TRIP_ATOL_ANGLE
    np.testing.assert_allclose(est.force_magnitude, f_n, rtol=ROUND_TRIP_RTOL_FORCE, atol=1e-3)


def test_wrench_satisfies_the_papers_moment_relation(rng):
    gamma = rng.uniform(-np.pi / 2, np.pi / 2, 100)
    f_n, f_t = rng.uniform(0, 100, 100), rng.uniform(-30, 30, 100)
    w = np.asarray(contact_wrench(jnp.asarray(gamma), jnp.asarray(f_n), jnp.asarray(f_t), GEO))
    # M_z = F_x r cos γ - F_y r sin γ  (paper, contact location estimation)
    r = GEO.radius
    np.testing.assert_allclose(w[:, 2], w[:, 0] * r * np.cos(gamma) - w[:, 1] * r * np.sin(gamma),
                               atol=1e-3)


def test_rigid_wrench_of_a_force_vector_matches_the_contact_form(rng):
    gamma = rng.uniform(-1.5, 1.5, 50)
    f_n, f_t = rng.uniform(0, 100, 50), rng.uniform(-30, 30, 50)
    n, t = contact_normal(gamma), contact_tangent(gamma)
    force = -f_n[:, None] * n + f_t[:, None] * t
    a = rigid_bumper_wrench(force, contact_point(gamma, GEO), GEO)
    b = contact_wrench(gamma, f_n, f_t, GEO)
    np.testing.assert_allclose(a, b, atol=1e-3)


def test_inconsistent_wrench_falls_back_to_the_reference_real_part(rng):
    a, b = rng.uniform(-50, 50, 500), rng.uniform(-50, 50, 500)
    amp = np.hypot(a, b)
    c = np.sign(rng.uniform(-1, 1, 500)) * amp * rng.uniform(1.01, 3.0, 500)
    wrench = jnp.asarray(np.stack([a, b, c * GEO.radius], -1), jnp.float32)
    est = estimate_contact(wrench, GEO)
    assert not bool(jnp.any(est.consistent))
    # The reference code: real part of -i log((c + i sqrt(a²+b²-c²)) / (a + i b)), complex sqrt.
    ref = np.real(-1j * np.log((c + 1j * np.sqrt((a * a + b * b - c * c).astype(complex)))
                               / (a + 1j * b)))
    err = np.asarray(wrap_angle(est.contact_angle - ref))
    assert np.max(np.abs(err)) < 1e-4
    assert np.all(np.isfinite(est.force_magnitude))


def test_consistent_branch_matches_the_complex_log_formula(rng):
    gamma = rng.uniform(-np.pi / 2, np.pi / 2, 500)
    f_n, f_t = rng.uniform(1, 100, 500), rng.uniform(-20, 20, 500)
    w = np.asarray(contact_wrench(gamma, f_n, f_t, GEO), np.float64)
    a, b, c = w[:, 0], w[:, 1], w[:, 2] / GEO.radius
    ref = np.real(-1j * np.log((c + 1j * np.sqrt(a * a + b * b - c * c + 0j)) / (a + 1j * b)))
    est = estimate_contact(jnp.asarray(w, jnp.float32), GEO)
    assert np.max(np.abs(np.asarray(wrap_angle(est.contact_angle - ref)))) < 1e-4


def test_zero_force_is_flagged_and_finite_with_finite_gradients():
    zero = jnp.zeros(3)
    est = estimate_contact(zero, GEO)
    assert not bool(est.valid)
    assert float(est.contact_angle) == 0.0 and float(est.force_magnitude) == 0.0

    def f(w):
        e = estimate_contact(w, GEO)
        return e.contact_angle + e.force_magnitude

    for w in (zero, jnp.array([0.0, 0.0, 1.0]), jnp.array([1e-5, 0.0, 0.0])):
        g = jax.grad(f)(w)
        assert bool(jnp.all(jnp.isfinite(g))), (w, g)


def test_gradient_finite_at_pure_tangential_force():
    # f_n = 0, f_t ≠ 0: |c / A| = 1 exactly, where d acos diverges.
    w = contact_wrench(jnp.array(0.3), jnp.array(0.0), jnp.array(10.0), GEO)
    g = jax.grad(lambda w: estimate_contact(w, GEO).contact_angle)(w)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_six_axis_input_uses_fx_fy_mz():
    w3 = jnp.array([10.0, 20.0, -1.0])
    w6 = jnp.array([10.0, 20.0, 99.0, 5.0, -5.0, -1.0])
    a, b = estimate_contact(w3, GEO), estimate_contact(w6, GEO)
    assert float(a.contact_angle) == float(b.contact_angle)


def test_jacobian_inverse_over_the_arc():
    gamma = jnp.linspace(-np.pi / 2, np.pi / 2, 181)
    prod = jacobian(gamma, GEO) @ jacobian_inverse(gamma, GEO)
    np.testing.assert_allclose(prod, np.broadcast_to(np.eye(2), prod.shape), atol=JACOBIAN_ATOL)


def test_jacobian_is_the_contact_point_velocity(rng):
    # A unicycle moving with (v, ω) moves the body-fixed point c with v e_x + ω ẑ × c.
    gamma = rng.uniform(-1.5, 1.5, 20)
    vw = rng.uniform(-1, 1, (20, 2))
    c = np.asarray(contact_point(gamma, GEO))
    expected = np.stack([vw[:, 0] - vw[:, 1] * c[:, 1], vw[:, 1] * c[:, 0]], -1)
    got = np.einsum("nij,nj->ni", np.asarray(jacobian(gamma, GEO)), vw)
    np.testing.assert_allclose(got, expected, atol=1e-6)
