"""The crowd scenario family (issue 14, Experiment B): the collision family unchanged, the
crowd's shapes, placement rules, determinism and validation, and a short simulation."""

import dataclasses
import hashlib

import jax
import numpy as np
import pytest

from jaxslide.config import ConfigError, load_run_config, scenario_config_from_dict
from jaxslide.geometry import QOLO_BUMPER_OFFSET, QOLO_BUMPER_RADIUS
from jaxslide.model import scenarios as S
from jaxslide.model.scenarios import (BEHAVIOURS, ScenarioConfig, Scenarios, crowd_roles,
                                      generate_scenarios, stance_pass_time)
from jaxslide.simulate import SimConfig, SimParams, simulate

#: SHA-256 of every Scenarios leaf (float32), recorded from the generator before the crowd
#: family was added: the default ScenarioConfig, configs/default.toml's, and one with
#: bystanders and a speed range (count 50, seed 3, 3 bystanders, speeds in [0.3, 1.2]).
COLLISION_DIGESTS = {
    "default": "ff4d23ae9b9d23c0e142fa0a511594052b58e40227db9ce940dd0f7595099898",
    "default.toml": "0776caaa69d363f3be9628d518feb638eaab4a51aecb923cbad1fd1807fc4aa5",
    "bystanders": "af65ec0956b38dc659f3ef2200ba41308b2e12652fad3b916cb1b0c8ac297b88",
}
#: The adversary's body is at its meeting point at t_c to within [m] (the generator's
#: free-body timing against the backend's own integration, float32) ...
MEET_TOLERANCE = 0.01
#: ... and first touches the bumper within this of t_c [s] (the control period is 5 ms).
ONSET_TOLERANCE = 0.011
#: Walkers move at their walking velocity before any contact, to within [m].
WALK_TOLERANCE = 1e-3

CROWD = ScenarioConfig(family="crowd", count=64, seed=5, speeds=(0.65,),
                       attractor_distance=7.0, walking_speed_range=(0.6, 1.3))


def _digest(sc: Scenarios) -> str:
    h = hashlib.sha256()
    for f in dataclasses.fields(Scenarios):
        x = np.ascontiguousarray(np.asarray(getattr(sc, f.name)))
        h.update(f"{f.name}:{x.dtype.str}:{x.shape}".encode())
        h.update(x.tobytes())
    return h.hexdigest()


def _np(sc: Scenarios) -> dict:
    return {f.name: np.asarray(getattr(sc, f.name), float) for f in dataclasses.fields(sc)}


@pytest.mark.parametrize("name, config", [
    ("default", ScenarioConfig()),
    ("default.toml", None),
    ("bystanders", ScenarioConfig(count=50, seed=3, bystanders=3, speed_range=(0.3, 1.2))),
])
def test_collision_family_is_bit_identical(name, config):
    if config is None:
        config = load_run_config("configs/default.toml").scenarios
    assert config.family == "collision"
    with jax.enable_x64(False):
        assert _digest(generate_scenarios(config)) == COLLISION_DIGESTS[name]
        # The crowd fields do not enter the collision family's draws.
        other = dataclasses.replace(config, crowd_size=2, adversary_fraction=0.9,
                                    contact_distance_range=(4.0, 5.0))
        assert _digest(generate_scenarios(other)) == COLLISION_DIGESTS[name]


def test_crowd_shapes_roles_and_ranges():
    sc = generate_scenarios(CROWD)
    n, p = CROWD.count, 1 + CROWD.crowd_size
    assert p == 8
    for f in dataclasses.fields(Scenarios):
        assert getattr(sc, f.name).shape[0] == n, f.name
    assert sc.ped_position.shape == sc.ped_velocity.shape == sc.ped_step.shape == (n, p, 2)
    for name in ("ped_radius", "ped_mass", "ped_stance_stiffness", "ped_max_force",
                 "ped_step_time", "ped_step_duration", "ped_visible", "ped_type"):
        assert getattr(sc, name).shape == (n, p), name
    a = _np(sc)
    assert np.all(np.isfinite(np.concatenate([v.ravel() for v in a.values()])))
    assert np.all(a["nominal_speed"] == np.float32(0.65))
    assert np.all(a["attractor"] == [7.0, 0.0]) and np.all(a["robot_pose"] == 0.0)
    roles = np.array(crowd_roles(p))
    assert list(roles) == ["target", "screen", "crosser", "counterflow", "bystander",
                           "crosser", "counterflow", "bystander"]
    adversary = a["behaviour"] == BEHAVIOURS.index("adversarial")
    assert set(a["behaviour"]) <= {BEHAVIOURS.index("adversarial"), BEHAVIOURS.index("walking")}
    assert 0 < adversary.sum() < n  # adversary_fraction 0.5 of 64
    walkers = np.isin(roles, ["crosser", "counterflow"])
    speed = np.linalg.norm(a["ped_velocity"], axis=-1)
    lo, hi = CROWD.walking_speed_range
    assert np.all((speed[:, walkers] >= lo - 1e-6) & (speed[:, walkers] <= hi + 1e-6))
    assert np.all(a["ped_stance_stiffness"][:, walkers] == 0.0)  # walkers: no stance spring
    standing = np.isin(roles, ["screen", "bystander"])
    assert np.all(speed[:, standing] == 0.0) and np.all(a["ped_stance_stiffness"][:, standing] > 0)
    # Target: a braced adversary at rest, or a visible walker with no stance spring.
    assert np.all(speed[adversary, 0] == 0.0)
    assert np.all(a["ped_stance_stiffness"][adversary, 0] > 0)
    assert np.all(a["ped_stance_stiffness"][~adversary, 0] == 0.0)
    assert np.all((speed[~adversary, 0] >= lo - 1e-6) & (speed[~adversary, 0] <= hi + 1e-6))
    # Only the adversary steps; only it is invisible.
    assert np.all(a["ped_step"][:, 1:] == 0.0) and np.all(a["ped_step"][~adversary, 0] == 0.0)
    assert np.all(a["ped_visible"][:, 1:] == 1.0)
    np.testing.assert_array_equal(a["ped_visible"][:, 0], np.where(adversary, 0.0, 1.0))
    # Counter-flow walks towards the robot beside the path; bystanders stand beside it.
    flow = roles == "counterflow"
    assert np.all(a["ped_velocity"][:, flow, 0] < 0.0)
    assert np.all(a["ped_velocity"][:, flow, 1] == 0.0)
    lat_lo, lat_hi = S.CROWD_LATERAL_RANGE
    for role in ("counterflow", "bystander"):
        y = np.abs(a["ped_position"][:, roles == role, 1])
        assert np.all((y >= lat_lo - 1e-6) & (y <= lat_hi + 1e-6))
    x = a["ped_position"][:, roles == "bystander", 0]
    assert np.all((x >= 1.0 - 1e-6) & (x <= CROWD.attractor_distance - 0.5 + 1e-6))


def test_crowd_is_seeded_and_deterministic():
    a, b = generate_scenarios(CROWD), generate_scenarios(CROWD)
    assert _digest(a) == _digest(b)
    c = generate_scenarios(dataclasses.replace(CROWD, seed=6))
    assert not np.array_equal(np.asarray(a.ped_position), np.asarray(c.ped_position))
    # The config file route gives the same scenarios as the dataclass.
    table = {"family": "crowd", "count": 64, "seed": 5, "speeds": [0.65],
             "attractor_distance": 7.0, "walking_speed_range": [0.6, 1.3]}
    assert _digest(generate_scenarios(scenario_config_from_dict(table))) == _digest(a)


def _segment_distance(point, a, b):
    """Distance [m] from point (..., 2) to the segment a–b (..., 2)."""
    ab = b - a
    t = np.clip(np.sum((point - a) * ab, -1) / np.sum(ab * ab, -1), 0.0, 1.0)
    return np.linalg.norm(point - (a + t[..., None] * ab), axis=-1)


def _adversary_kinematics(a):
    """Per scenario: meeting point (N, 2), t_pass and t_c (N,) by hand from the step."""
    body = S.PEDESTRIAN_BODY
    types = np.array(S.PEDESTRIAN_TYPES)[np.asarray(a["ped_type"][:, 0], int)]
    length = np.linalg.norm(a["ped_step"][:, 0], axis=-1)
    t_pass = stance_pass_time(a["ped_mass"][:, 0], a["ped_stance_stiffness"][:, 0],
                              a["ped_stance_damping"][:, 0],
                              [body[t]["braced_force"] for t in types], length,
                              a["ped_step_duration"][:, 0], S.ADVERSARY_MEET_FRACTION * length)
    meet = a["ped_position"][:, 0] + S.ADVERSARY_MEET_FRACTION * a["ped_step"][:, 0]
    return meet, t_pass, a["ped_step_time"][:, 0] + t_pass


def test_adversary_is_invisible_occluded_and_meets_the_bumper():
    a = _np(generate_scenarios(dataclasses.replace(CROWD, count=256, adversary_fraction=1.0)))
    assert np.all(a["behaviour"] == BEHAVIOURS.index("adversarial"))
    assert np.all(a["ped_visible"][:, 0] == 0.0)
    start, step, r0, r1 = (a["ped_position"][:, 0], a["ped_step"][:, 0], a["ped_radius"][:, 0],
                           a["ped_radius"][:, 1])
    screen = a["ped_position"][:, 1]
    # Occluded: the line of sight from the robot's start passes through the screen's legs.
    assert np.all(_segment_distance(screen, np.zeros_like(start), start) <= r1 + 1e-6)
    # The screen stands clear of the adversary's path and of the robot's straight corridor.
    assert np.all(_segment_distance(screen, start, start + step) > r0 + r1)
    assert np.all(np.abs(screen[:, 1]) > QOLO_BUMPER_RADIUS + r1)
    # The step: across the path (perpendicular), at the configured mean speed, from the side.
    assert np.all(np.abs(step[:, 0]) < 1e-6)
    assert np.all(np.sign(step[:, 1]) == -np.sign(start[:, 1]))
    np.testing.assert_allclose(np.linalg.norm(step, axis=-1) / a["ped_step_duration"][:, 0],
                               CROWD.adversarial_step_speed, rtol=1e-5)
    # By hand: at t_c the straight-driving robot's bumper centre is r_b + r_p from the
    # meeting point, at the design angle; the step starts after the hidden time.
    meet, _, t_c = _adversary_kinematics(a)
    v = a["nominal_speed"]
    bumper = np.stack([v * t_c + QOLO_BUMPER_OFFSET, np.zeros_like(v)], -1)
    np.testing.assert_allclose(np.linalg.norm(meet - bumper, axis=-1), QOLO_BUMPER_RADIUS + r0,
                               atol=1e-5)
    rel = meet - bumper
    np.testing.assert_allclose(np.arctan2(rel[:, 1], rel[:, 0]), a["impact_angle"], atol=1e-5)
    assert np.all(a["ped_step_time"][:, 0] >= S.ADVERSARY_HIDDEN_TIME - 1e-5)
    lo, hi = CROWD.contact_distance_range
    assert np.all(v * t_c >= lo - 1e-4)
    assert np.all((v * t_c <= hi + 1e-4) | np.isclose(a["ped_step_time"][:, 0],
                                                      S.ADVERSARY_HIDDEN_TIME, atol=1e-4))


def test_stance_pass_time_matches_a_coarse_hand_integration():
    # A unit step of 1 m over 0.5 s, 80 kg on 1000 N/m, 800 N·s/m, 250 N: passes 0.95 m
    # when the same ODE integrated at 0.1 ms does.
    t = stance_pass_time([80.0], [1000.0], [800.0], [250.0], [1.0], [0.5], [0.7])[0]
    x = v = 0.0
    dt = 1e-4
    for k in range(200_000):
        u = min(k * dt / 0.5, 1.0)
        s = 1000.0 * (u * u * (3 - 2 * u) - x) + 800.0 * (6 * u * (1 - u) / 0.5 - v)
        v += dt * s / np.sqrt(1 + (s / 250.0) ** 2) / 80.0
        x += dt * v
        if x >= 0.7:
            break
    assert abs(t - k * dt) < 5e-3
    with pytest.raises(ValueError, match="never passes"):
        stance_pass_time([80.0], [1000.0], [800.0], [250.0], [1.0], [0.5], [1.5], limit=3.0)


def test_crossers_cross_the_straight_path_ahead_of_the_robot():
    a = _np(generate_scenarios(dataclasses.replace(CROWD, count=256)))
    roles = np.array(crowd_roles(8))
    v, run = a["nominal_speed"], CROWD.attractor_distance / a["nominal_speed"]
    for i in np.where(roles == "crosser")[0]:
        p, vel, r = a["ped_position"][:, i], a["ped_velocity"][:, i], a["ped_radius"][:, i]
        assert np.all(vel[:, 0] == 0.0) and np.all(np.abs(vel[:, 1]) > 0)  # perpendicular
        t_cross = -p[:, 1] / vel[:, 1]
        assert np.all((t_cross >= 0.1 * run - 1e-4) & (t_cross <= run + 1e-4))
        # The straight-driving robot never touches them: bumper-legs clearance at all times.
        t = np.linspace(0.0, run, 2001)[:, None]
        gap = np.hypot(p[:, 0] - (v * t + QOLO_BUMPER_OFFSET), p[:, 1] + vel[:, 1] * t)
        assert np.all(gap - QOLO_BUMPER_RADIUS - r > S.CROSS_CLEARANCE - 1e-3)


@pytest.mark.parametrize("table, fragments", [
    ({"crowd_size": 0}, ["scenarios.crowd_size = 0", "[1, 63]"]),
    ({"crowd_size": 64}, ["scenarios.crowd_size = 64", "[1, 63]"]),
    ({"crowd_size": 2.5}, ["scenarios.crowd_size", "an integer", "2.5"]),
    ({"family": "mob"}, ["scenarios.family = 'mob'", "collision", "crowd"]),
    ({"adversary_fraction": 1.5}, ["scenarios.adversary_fraction = 1.5", "[0.0, 1.0]"]),
    ({"contact_distance_range": [1.0, 3.0]}, ["contact_distance_range[0]", "1.0", "[1.5, 20.0]"]),
    ({"contact_distance_range": [3.0, 2.0]}, ["contact_distance_range", "low"]),
    ({"family": "crowd", "bystanders": 2}, ["scenarios.bystanders = 2", "crowd_size"]),
    ({"family": "crowd", "walking_speed_range": [0.0, 1.0]},
     ["scenarios.walking_speed_range = [0.0, 1.0]", "0.2"]),
    ({"family": "crowd", "attractor_distance": 4.0},
     ["contact_distance_range = [2.0, 3.5]", "attractor_distance = 4.0", "1.0 m"]),
])
def test_crowd_config_errors_name_field_value_and_range(table, fragments):
    with pytest.raises(ConfigError) as err:
        scenario_config_from_dict(table)
    for fragment in fragments:
        assert fragment in str(err.value), (fragment, str(err.value))


def test_crowd_config_file():
    run = load_run_config("configs/crowd.toml")
    c = run.scenarios
    assert (c.family, c.crowd_size, c.speeds) == ("crowd", 7, (0.65,))
    sc = generate_scenarios(dataclasses.replace(c, count=8))
    assert sc.ped_position.shape == (8, 8, 2)
    assert run.sim.horizon * 0.65 > c.attractor_distance


def test_short_simulation_of_four_crowd_scenarios():
    """Two with the adversary, two without, linear DS: finite; the adversary's body is at its
    meeting point when the bumper arrives, and touches it then; walkers walk."""
    adv = generate_scenarios(dataclasses.replace(CROWD, count=2, adversary_fraction=1.0))
    walk = generate_scenarios(dataclasses.replace(CROWD, count=2, adversary_fraction=0.0))
    sc = jax.tree_util.tree_map(lambda x, y: np.concatenate([x, y]), adv, walk)
    a = _np(sc)
    meet, _, t_c = _adversary_kinematics(a)
    horizon = float(np.ceil(t_c[:2].max() + 1.0))
    result = jax.device_get(simulate(SimParams(), sc, SimConfig(horizon=horizon, record=True)))
    m, tr = result.metrics, result.trajectory
    for f in dataclasses.fields(m):
        assert np.all(np.isfinite(np.asarray(getattr(m, f.name), float))), f.name
    assert np.all(np.isfinite(tr.pose)) and np.all(np.isfinite(tr.ped_position))
    assert np.all(np.asarray(m.contacted)[:2])
    for i in range(2):
        k = int(np.argmin(np.abs(tr.time[i] - t_c[i])))
        assert np.linalg.norm(tr.ped_position[i, k, 0] - meet[i]) < MEET_TOLERANCE
        onset = tr.time[i][np.argmax(tr.ped_force[i, :, 0] > 1.0)]
        assert abs(onset - t_c[i]) < ONSET_TOLERANCE
    # Walkers (crossers, counter-flow, the visible target) move at their velocity until a
    # contact: compare with p0 + v t over the first second (no one is near the robot then).
    roles = np.array(crowd_roles(8))
    walkers = np.isin(roles, ["crosser", "counterflow"])
    k = int(np.argmin(np.abs(tr.time[0] - 1.0)))
    for i in range(4):
        walking = a["behaviour"][i] == BEHAVIOURS.index("walking")
        moving = walkers | ((roles == "target") & walking)
        t = tr.time[i][k]
        expected = a["ped_position"][i] + a["ped_velocity"][i] * t
        assert np.all(tr.ped_force[i, :k] < 1e-3)
        np.testing.assert_allclose(tr.ped_position[i, k][moving], expected[moving],
                                   atol=WALK_TOLERANCE)
