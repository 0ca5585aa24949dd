"""Collision scenarios: a batched pytree, generated from a seed and a validated config.

A scenario is one robot driving a linear DS towards an attractor while ``P`` pedestrians
stand, walk or step into its path. Every leaf has a leading batch axis ``(N, ...)``.
:class:`ScenarioConfig` checks its fields against :data:`jaxslide.ranges.SCENARIOS` when
built, so that a bad value fails with its name, its value and the allowed range before
anything is traced; the ``[scenarios]`` table of a config file is parsed by
:mod:`jaxslide.config`.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.geometry import QOLO_BUMPER_OFFSET, QOLO_BUMPER_RADIUS
from jaxslide.model.params import ISO_SHIN_STIFFNESS
from jaxslide.pytree import pytree_dataclass
from jaxslide.ranges import SCENARIOS
from jaxslide.validate import (ConfigError, check_choices, check_entries, check_fields,
                               check_range, check_weights)

PEDESTRIAN_TYPES = ("adult", "child")
BEHAVIOURS = ("static", "walking", "adversarial")

#: Pedestrian body models at bumper height (lower legs). The contact stiffness is the
#: ISO/TS 15066 shin value for both; ISO gives no child values, so the child differs in
#: mass, leg radius and stance only.
PEDESTRIAN_BODY = {
    # mass [kg], leg-pair radius [m], stance stiffness [N/m], stance damping [N·s/m],
    # largest stance force when braced / when walking [N].
    # Adult radius 0.18: circle enclosing both shins at bumper height (hip-width stance,
    # ≈ 0.36 m across the pair). Stance 1000 N/m, 800 N·s/m: a braced adult yields a few cm
    # under ~50 N and recovers over ~0.8 s. A braced adult resists up to ~250 N before
    # stepping; a walker who bumps into something pushes on with ~60 N, not with the
    # full stance (walkers track their walking velocity, with no position spring).
    "adult": dict(mass=80.0, radius=0.18, stance_stiffness=1000.0, stance_damping=800.0,
                  braced_force=250.0, walking_force=60.0),
    "child": dict(mass=30.0, radius=0.08, stance_stiffness=800.0, stance_damping=250.0,
                  braced_force=100.0, walking_force=25.0),
}


@pytree_dataclass
class Scenarios:
    """A batch of N collision scenarios with P pedestrians each (pedestrian 0 is the one
    the robot is aimed at; the others are bystanders).

    nominal_speed: (N,) planner speed |ẋ_u| [m/s];  impact_angle: (N,) design γ₀ [rad]
    robot_pose: (N, 3) initial (x, y, θ) [m, m, rad];  attractor: (N, 2) [m]
    ped_position: (N, P, 2) initial centre [m];  ped_velocity: (N, P, 2) walking velocity [m/s]
    ped_radius, ped_mass: (N, P) [m], [kg];  ped_body_stiffness: (N, P) [N/m]
    ped_stance_stiffness, ped_stance_damping: (N, P) braced stance [N/m], [N·s/m]
        (a walker has no stance spring: it tracks its walking velocity through the damping)
    ped_max_force: (N, P) largest force the stance (or the walking intent) exerts [N]
    ped_step: (N, P, 2) adversarial step displacement [m] (0: no step)
    ped_step_time, ped_step_duration: (N, P) start and duration of the step [s]
    ped_visible: (N, P) 1 where the high-level planner sees the pedestrian, 0 where it does not
        (the adversarial pedestrian who steps out: only the sliding DS meets it, on contact)
    ped_type: (N, P) int index into PEDESTRIAN_TYPES;  behaviour: (N,) index into BEHAVIOURS
    friction: (N,) Coulomb μ at the bumper
    sensor_offset: (N, 6) F/T offset in units of the sensor's ``offset_scale`` [-]
    key: (N, 2) uint32 noise key
    """

    nominal_speed: jnp.ndarray
    impact_angle: jnp.ndarray
    robot_pose: jnp.ndarray
    attractor: jnp.ndarray
    ped_position: jnp.ndarray
    ped_velocity: jnp.ndarray
    ped_radius: jnp.ndarray
    ped_mass: jnp.ndarray
    ped_body_stiffness: jnp.ndarray
    ped_stance_stiffness: jnp.ndarray
    ped_stance_damping: jnp.ndarray
    ped_max_force: jnp.ndarray
    ped_step: jnp.ndarray
    ped_step_time: jnp.ndarray
    ped_step_duration: jnp.ndarray
    ped_visible: jnp.ndarray
    ped_type: jnp.ndarray
    behaviour: jnp.ndarray
    friction: jnp.ndarray
    sensor_offset: jnp.ndarray
    key: jnp.ndarray

    @property
    def size(self) -> int:
        return self.nominal_speed.shape[0]

    def take(self, index) -> "Scenarios":
        """Sub-batch (index: int array or slice)."""
        return jax.tree_util.tree_map(lambda x: x[index], self)


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """Validated scenario-generator settings (the ``[scenarios]`` table of a config file).

    Each scenario draws: a speed from ``speeds`` (or uniformly in ``speed_range``), an impact
    angle uniformly in ``impact_angle_range``, a pedestrian type and a behaviour by the given
    weights, then jitters the physics (friction, stance) by ``jitter``.
    """

    count: int = 64
    seed: int = 0
    speeds: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25)
    speed_range: tuple[float, float] | None = None
    impact_angle_range: tuple[float, float] = (-1.0, 1.0)
    pedestrian_types: tuple[str, ...] = ("adult", "child")
    pedestrian_weights: tuple[float, ...] = (0.7, 0.3)
    behaviours: tuple[str, ...] = ("static", "walking", "adversarial")
    behaviour_weights: tuple[float, ...] = (0.4, 0.4, 0.2)
    walking_speed_range: tuple[float, float] = (0.3, 1.2)
    adversarial_step_speed: float = 2.0
    bystanders: int = 0
    attractor_distance: float = 4.5
    approach_time: float = 1.0
    friction_range: tuple[float, float] = (0.2, 0.4)
    jitter: float = 0.1

    def __post_init__(self):
        sec, r = "scenarios", SCENARIOS
        check_fields(sec, self, r, ("count", "seed", "bystanders", "adversarial_step_speed",
                                    "attractor_distance", "approach_time", "jitter"))
        if not self.speeds and self.speed_range is None:
            raise ConfigError("scenarios.speeds: give at least one speed, or speed_range")
        check_entries(sec, "speeds", self.speeds, *r["speeds"])
        if self.speed_range is not None:
            check_range(sec, "speed_range", self.speed_range, *r["speed_range"])
        check_range(sec, "impact_angle_range", self.impact_angle_range, *r["impact_angle_range"])
        check_choices(sec, "pedestrian_types", self.pedestrian_types, PEDESTRIAN_TYPES)
        check_weights(sec, "pedestrian_weights", self.pedestrian_weights,
                      len(self.pedestrian_types), *r["pedestrian_weights"])
        check_choices(sec, "behaviours", self.behaviours, BEHAVIOURS)
        check_weights(sec, "behaviour_weights", self.behaviour_weights, len(self.behaviours),
                      *r["behaviour_weights"])
        check_range(sec, "walking_speed_range", self.walking_speed_range,
                    *r["walking_speed_range"])
        check_range(sec, "friction_range", self.friction_range, *r["friction_range"])


def _pedestrian_columns(types: np.ndarray, jitter: np.ndarray) -> dict[str, np.ndarray]:
    cols = {}
    for field in ("mass", "radius", "stance_stiffness", "stance_damping", "braced_force",
                  "walking_force"):
        base = np.array([PEDESTRIAN_BODY[PEDESTRIAN_TYPES[t]][field] for t in types.ravel()])
        cols[field] = base.reshape(types.shape)
    cols["stance_stiffness"] = cols["stance_stiffness"] * (1.0 + jitter)
    return cols


def generate_scenarios(config: ScenarioConfig) -> Scenarios:
    """Draw ``config.count`` scenarios from ``config.seed`` (NumPy generator: reproducible
    across platforms and JAX versions)."""
    rng = np.random.default_rng(config.seed)
    n, p = config.count, 1 + config.bystanders
    if config.speed_range is not None:
        speed = rng.uniform(*config.speed_range, size=n)
    else:
        speed = rng.choice(np.asarray(config.speeds, float), size=n)
    angle = rng.uniform(*config.impact_angle_range, size=n)
    w = np.asarray(config.pedestrian_weights, float)
    ped_types = rng.choice([PEDESTRIAN_TYPES.index(t) for t in config.pedestrian_types],
                           size=(n, p), p=w / w.sum())
    w = np.asarray(config.behaviour_weights, float)
    behaviour = rng.choice([BEHAVIOURS.index(b) for b in config.behaviours], size=n,
                           p=w / w.sum())
    walk_speed = rng.uniform(*config.walking_speed_range, size=n)
    walk_heading = math.pi + rng.uniform(-0.5, 0.5, size=n)  # towards the robot
    # An adversarial step comes from the side of the impact angle; this draw is no longer
    # used but stays so that a seed keeps giving the same scenarios.
    rng.choice([-1.0, 1.0], size=n)
    jitter = config.jitter * rng.uniform(-1.0, 1.0, size=(n, p))
    friction = rng.uniform(*config.friction_range, size=n)
    offset = rng.normal(size=(n, 6))
    keys = rng.integers(0, 2**32, size=(n, 2), dtype=np.uint32)
    bystander = rng.uniform(-1.0, 1.0, size=(n, p, 2))
    return build_scenarios(
        speed=speed, angle=angle, behaviour=behaviour, ped_types=ped_types,
        walk_velocity=walk_speed[:, None] * np.stack([np.cos(walk_heading), np.sin(walk_heading)], -1),
        jitter=jitter, friction=friction, offset=offset, keys=keys,
        bystander=bystander, attractor_distance=config.attractor_distance,
        approach_time=config.approach_time, step_speed=config.adversarial_step_speed)


def build_scenarios(*, speed, angle, behaviour, ped_types, walk_velocity, jitter, friction,
                    offset, keys, bystander=None, attractor_distance=4.5, approach_time=1.0,
                    step_speed=2.0) -> Scenarios:
    """Place robot and pedestrians so that pedestrian 0 meets the bumper at ``angle``.

    The robot starts at the origin heading +x at ``speed``; contact is due after
    ``approach_time`` (at least 0.3 m of free driving). Pedestrian 0's centre at that moment
    is ``c = b + (r_b + r_p) n(γ₀)`` with ``b`` the bumper centre; a walker starts where its
    constant velocity brings it to ``c``; an adversarial pedestrian stands 1 m to the side and
    steps to ``c`` at ``step_speed``, arriving as the robot does. Bystanders (pedestrians
    1..P-1) stand still 1.2–2.5 m ahead and 0.9–1.6 m to either side of the straight path.
    """
    speed = np.asarray(speed, float)
    n, p = ped_types.shape
    cols = _pedestrian_columns(ped_types, jitter)
    radius = cols["radius"]
    t_c = np.maximum(approach_time, 0.3 / speed)
    reach = QOLO_BUMPER_RADIUS + radius[:, 0]
    meet = np.stack([speed * t_c + QOLO_BUMPER_OFFSET + reach * np.cos(angle),
                     reach * np.sin(angle)], -1)
    position = np.zeros((n, p, 2))
    velocity = np.zeros((n, p, 2))
    step = np.zeros((n, p, 2))
    step_time = np.zeros((n, p))
    step_duration = np.full((n, p), 0.5)
    walking = behaviour == BEHAVIOURS.index("walking")
    adversarial = behaviour == BEHAVIOURS.index("adversarial")
    velocity[:, 0] = np.where(walking[:, None], walk_velocity, 0.0)
    position[:, 0] = meet - velocity[:, 0] * t_c[:, None]
    start = meet + np.stack([np.zeros(n), np.sign(angle + 1e-9) * 1.0], -1)
    start = np.where(adversarial[:, None], start, position[:, 0])
    position[:, 0] = start
    step[:, 0] = np.where(adversarial[:, None], meet - start, 0.0)
    step_duration[:, 0] = np.where(adversarial, 1.0 / step_speed, 0.5)
    step_time[:, 0] = np.where(adversarial, t_c - step_duration[:, 0], 0.0)
    if p > 1:
        u = bystander if bystander is not None else np.zeros((n, p, 2))
        ahead = 1.85 + 0.65 * u[:, 1:, 0]
        lateral = np.sign(u[:, 1:, 1] + 1e-9) * (1.25 + 0.35 * np.abs(u[:, 1:, 1]))
        position[:, 1:] = np.stack([ahead, lateral], -1)
    is_walker = np.zeros((n, p), bool)
    is_walker[:, 0] = walking
    visible = np.ones((n, p))
    visible[:, 0] = np.where(adversarial, 0.0, 1.0)
    zeros = np.zeros(n)
    # Default float: float32, or float64 under jax.enable_x64 (gradient checks).
    as32 = lambda x: jnp.asarray(x, jnp.result_type(float))  # noqa: E731
    return Scenarios(
        nominal_speed=as32(speed), impact_angle=as32(angle),
        robot_pose=as32(np.stack([zeros, zeros, zeros], -1)),
        attractor=as32(np.stack([np.full(n, attractor_distance), zeros], -1)),
        ped_position=as32(position), ped_velocity=as32(velocity),
        ped_radius=as32(radius), ped_mass=as32(cols["mass"]),
        ped_body_stiffness=as32(np.full((n, p), ISO_SHIN_STIFFNESS)),
        ped_stance_stiffness=as32(np.where(is_walker, 0.0, cols["stance_stiffness"])),
        ped_stance_damping=as32(cols["stance_damping"]),
        ped_max_force=as32(np.where(is_walker, cols["walking_force"], cols["braced_force"])),
        ped_step=as32(step), ped_step_time=as32(step_time),
        ped_step_duration=as32(step_duration), ped_visible=as32(visible),
        ped_type=jnp.asarray(ped_types, jnp.int32), behaviour=jnp.asarray(behaviour, jnp.int32),
        friction=as32(friction), sensor_offset=as32(offset),
        key=jnp.asarray(keys, jnp.uint32))
