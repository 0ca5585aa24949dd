"""Collision scenarios: a batched pytree, generated from a seed and a validated config.

A scenario is one robot driving a linear DS towards an attractor while ``P`` pedestrians
stand, walk or step into its path. Every leaf has a leading batch axis ``(N, ...)``.
Two families (``ScenarioConfig.family``): ``"collision"`` (Experiment A: one pedestrian
aimed at the bumper, optional standing bystanders; :func:`build_scenarios`) and ``"crowd"``
(Experiment B: the robot drives through walking, counter-flowing and standing people while
an adversary, hidden behind one of them and invisible to the planner, steps out into the
bumper; :func:`build_crowd_scenarios`).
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
from jaxslide.validate import (ConfigError, check_choice, check_choices, check_entries,
                               check_fields, check_range, check_weights)

PEDESTRIAN_TYPES = ("adult", "child")
BEHAVIOURS = ("static", "walking", "adversarial")
FAMILIES = ("collision", "crowd")

#: Roles of the crowd family's pedestrians: 0 is the target (the adversary, or a visible
#: walker on a collision course), 1 the screen the adversary hides behind (standing), and
#: 2, 3, ... cycle through :data:`CROWD_CYCLE` (:func:`crowd_roles`).
CROWD_CYCLE = ("crosser", "counterflow", "bystander")
#: Lateral distance of the adversary's start from its meeting point with the bumper [m].
ADVERSARY_SIDE_RANGE = (1.0, 1.4)
#: The meeting point lies at this fraction of the adversary's step: the step aims a little
#: beyond it (5–7 cm further across the path), because the braced stance lags its moving
#: anchor and would only creep up to the step's end. At a 2 m/s step over 1.0–1.4 m an
#: adult's body (at most 250 N on 80 kg: 3.1 m/s²) passes the meeting point 1.5–2.0 s after
#: the step starts at 0.1–0.15 m/s, having stepped in front of the robot; a child's 0.9–1.0
#: s after it at 0.9–1.4 m/s (:func:`stance_pass_time`). A smaller fraction makes the body
#: arrive faster but leaves it standing further in, nearer the robot's centre line, where
#: the sliding DS stalls against a braced person (measured with the linear DS at 0.65 m/s:
#: 0.8 stalls the robot for 0.2 < |γ₀| < 0.9 rad, 0.95 for |γ₀| < 0.48 rad).
ADVERSARY_MEET_FRACTION = 0.95
#: The adversary starts its step at least this long after the start [s].
ADVERSARY_HIDDEN_TIME = 0.5
#: Gap between the screen's and the adversary's legs along the line of sight [m].
SCREEN_GAP_RANGE = (0.15, 0.35)
#: The line of sight from the robot's start passes within this fraction of the screen's
#: radius of its centre (the screen is turned towards the robot's view when the step starts
#: by at most that much).
SCREEN_COVER = 0.9
#: Crossers pass ahead of the straight-driving robot with at least this clearance between
#: bumper and legs [m], plus up to CROSS_EXTRA_LEAD [m] more.
CROSS_CLEARANCE = 0.3
CROSS_EXTRA_LEAD = 1.5
#: Lateral offset of counter-flowing walkers and standing bystanders from the path [m]
#: (beyond r_b + r_p = 0.51 m: the straight-driving robot misses them).
CROWD_LATERAL_RANGE = (0.8, 1.6)
#: The crowd's walkers need at least this walking speed [m/s] (a crosser must cross).
CROWD_MIN_WALKING_SPEED = 0.2
#: The adversary's meeting point lies at least this far before the attractor [m].
CROWD_GOAL_MARGIN = 1.0
#: Time step of the adversary's free-body timing (:func:`stance_pass_time`) [s]: the planar
#: backend's default physics step (5 ms control period, 4 sub-steps).
FREE_STEP_DT = 0.005 / 4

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


#: The Scenarios array each field of :class:`~jaxslide.model.params.PedestrianModel` scales.
PEDESTRIAN_MODEL_ARRAYS = {"stance_stiffness": "ped_stance_stiffness",
                           "stance_damping": "ped_stance_damping",
                           "max_force": "ped_max_force",
                           "body_stiffness": "ped_body_stiffness",
                           "friction": "friction"}


def with_pedestrian_model(model, scenarios):
    """``scenarios`` (any batch shape) with the factors of ``model`` (a PedestrianModel)
    multiplied onto their arrays (:data:`PEDESTRIAN_MODEL_ARRAYS`); traceable, and the
    identity, bit for bit, at the default factors of 1."""
    return scenarios.replace(**{array: getattr(scenarios, array) * getattr(model, field)
                                for field, array in PEDESTRIAN_MODEL_ARRAYS.items()})


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """Validated scenario-generator settings (the ``[scenarios]`` table of a config file).

    Each scenario draws: a speed from ``speeds`` (or uniformly in ``speed_range``), an impact
    angle uniformly in ``impact_angle_range``, a pedestrian type and a behaviour by the given
    weights, then jitters the physics (friction, stance) by ``jitter``.

    ``family = "crowd"`` (:func:`build_crowd_scenarios`) has ``1 + crowd_size`` pedestrians;
    a fraction ``adversary_fraction`` of its scenarios (each drawn independently) has the
    adversary (behaviour "adversarial"), the others a visible walker on a collision course
    (behaviour "walking"); pedestrian 0 meets the bumper after the robot has driven a distance
    drawn in ``contact_distance_range`` [m]. It uses speeds, impact_angle_range, the
    pedestrian types, walking_speed_range, adversarial_step_speed, attractor_distance,
    friction_range and jitter; not behaviours, behaviour_weights or approach_time, and
    bystanders must be 0. The collision family ignores the crowd fields (its draws do not
    depend on them).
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
    family: str = "collision"
    crowd_size: int = 7
    adversary_fraction: float = 0.5
    contact_distance_range: tuple[float, float] = (2.0, 3.5)

    def __post_init__(self):
        sec, r = "scenarios", SCENARIOS
        check_choice(sec, "family", self.family, FAMILIES)
        check_fields(sec, self, r, ("count", "seed", "bystanders", "adversarial_step_speed",
                                    "attractor_distance", "approach_time", "jitter",
                                    "crowd_size", "adversary_fraction"))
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
        check_range(sec, "contact_distance_range", self.contact_distance_range,
                    *r["contact_distance_range"])
        if self.family == "crowd":
            self._check_crowd()

    def _check_crowd(self):
        """The crowd family's cross-field conditions."""
        if self.bystanders != 0:
            raise ConfigError(f"scenarios.bystanders = {self.bystanders}: the crowd family has "
                              f"1 + crowd_size pedestrians; set crowd_size (allowed: "
                              f"bystanders = 0 with family = 'crowd')")
        low = self.walking_speed_range[0]
        if low < CROWD_MIN_WALKING_SPEED:
            raise ConfigError(f"scenarios.walking_speed_range = {list(self.walking_speed_range)}"
                              f": the crowd family's walkers need at least "
                              f"{CROWD_MIN_WALKING_SPEED} m/s (allowed: low ≥ "
                              f"{CROWD_MIN_WALKING_SPEED} with family = 'crowd')")
        far = self.contact_distance_range[1]
        if far + CROWD_GOAL_MARGIN > self.attractor_distance:
            raise ConfigError(f"scenarios.contact_distance_range = "
                              f"{list(self.contact_distance_range)} with attractor_distance = "
                              f"{self.attractor_distance}: contact must come at least "
                              f"{CROWD_GOAL_MARGIN} m before the attractor (allowed: high ≤ "
                              f"attractor_distance - {CROWD_GOAL_MARGIN})")


def _pedestrian_columns(types: np.ndarray, jitter: np.ndarray) -> dict[str, np.ndarray]:
    cols = {}
    types = np.asarray(types, int)
    for field in ("mass", "radius", "stance_stiffness", "stance_damping", "braced_force",
                  "walking_force"):
        table = np.array([float(PEDESTRIAN_BODY[t][field]) for t in PEDESTRIAN_TYPES])
        cols[field] = table[types]
    cols["stance_stiffness"] = cols["stance_stiffness"] * (1.0 + jitter)
    return cols


def _draw_speeds_angles_types(rng: np.random.Generator, config: ScenarioConfig, n: int,
                              p: int):
    """The draws both families start with, in this order: (n,) speeds [m/s] from ``speeds``
    (or uniform in ``speed_range``), (n,) impact angles [rad], (n, p) pedestrian type indices
    by ``pedestrian_weights``."""
    if config.speed_range is not None:
        speed = rng.uniform(*config.speed_range, size=n)
    else:
        speed = rng.choice(np.asarray(config.speeds, float), size=n)
    angle = rng.uniform(*config.impact_angle_range, size=n)
    w = np.asarray(config.pedestrian_weights, float)
    ped_types = rng.choice([PEDESTRIAN_TYPES.index(t) for t in config.pedestrian_types],
                           size=(n, p), p=w / w.sum())
    return speed, angle, ped_types


def generate_scenarios(config: ScenarioConfig) -> Scenarios:
    """Draw ``config.count`` scenarios of ``config.family`` from ``config.seed`` (NumPy
    generator: reproducible across platforms and JAX versions)."""
    if config.family == "crowd":
        return generate_crowd_scenarios(config)
    return build_scenarios(**collision_draws(config))


def collision_draws(config: ScenarioConfig) -> dict:
    """The collision family's random draws from ``config.seed``, as the keyword arguments of
    :func:`build_scenarios`: speed (N,) [m/s], angle (N,) γ₀ [rad], behaviour (N,) index into
    BEHAVIOURS, ped_types (N, P), walk_velocity (N, 2) [m/s], jitter (N, P), friction (N,),
    offset (N, 6), keys (N, 2) uint32, bystander (N, P, 2), and the config's placement
    constants. A sampler that draws some of them from another distribution (the importance
    sampling of ``jaxslide safety``) replaces those entries before building."""
    rng = np.random.default_rng(config.seed)
    n, p = config.count, 1 + config.bystanders
    speed, angle, ped_types = _draw_speeds_angles_types(rng, config, n, p)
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
    return dict(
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
    steps to ``c`` at ``step_speed``: its stance anchor arrives as the robot does, the braced
    body lags it (contact comes later, or not at all; the crowd family's
    :func:`stance_pass_time` times the step by the body's dynamics). Bystanders (pedestrians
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
    return _as_scenarios(
        speed=speed, angle=angle, attractor_distance=attractor_distance, position=position,
        velocity=velocity, cols=cols, is_walker=is_walker, step=step, step_time=step_time,
        step_duration=step_duration, visible=visible, ped_types=ped_types, behaviour=behaviour,
        friction=friction, offset=offset, keys=keys)


def _as_scenarios(*, speed, angle, attractor_distance, position, velocity, cols, is_walker,
                  step, step_time, step_duration, visible, ped_types, behaviour, friction,
                  offset, keys) -> Scenarios:
    """The :class:`Scenarios` pytree of the placed NumPy arrays (robot at the origin heading
    +x, attractor ``attractor_distance`` ahead): walkers (``is_walker``) get no stance spring
    and the walking force as their largest force, everyone else the braced stance."""
    n, p = ped_types.shape
    zeros = np.zeros(n)
    # Default float: float32, or float64 under jax.enable_x64 (gradient checks).
    as32 = lambda x: jnp.asarray(x, jnp.result_type(float))  # noqa: E731
    return Scenarios(
        nominal_speed=as32(speed), impact_angle=as32(angle),
        robot_pose=as32(np.stack([zeros, zeros, zeros], -1)),
        attractor=as32(np.stack([np.full(n, attractor_distance), zeros], -1)),
        ped_position=as32(position), ped_velocity=as32(velocity),
        ped_radius=as32(cols["radius"]), ped_mass=as32(cols["mass"]),
        ped_body_stiffness=as32(np.full((n, p), ISO_SHIN_STIFFNESS)),
        ped_stance_stiffness=as32(np.where(is_walker, 0.0, cols["stance_stiffness"])),
        ped_stance_damping=as32(cols["stance_damping"]),
        ped_max_force=as32(np.where(is_walker, cols["walking_force"], cols["braced_force"])),
        ped_step=as32(step), ped_step_time=as32(step_time),
        ped_step_duration=as32(step_duration), ped_visible=as32(visible),
        ped_type=jnp.asarray(ped_types, jnp.int32), behaviour=jnp.asarray(behaviour, jnp.int32),
        friction=as32(friction), sensor_offset=as32(offset),
        key=jnp.asarray(keys, jnp.uint32))


# --- the crowd family (Experiment B) --------------------------------------------------------

def crowd_roles(p: int) -> tuple[str, ...]:
    """Role of each of the crowd family's ``p`` pedestrians: "target" (0), "screen" (1), then
    :data:`CROWD_CYCLE` repeated ("crosser", "counterflow", "bystander", "crosser", ...)."""
    if p < 2:
        raise ValueError(f"a crowd has at least 2 pedestrians (target and screen), got {p}")
    return ("target", "screen") + tuple(CROWD_CYCLE[i % len(CROWD_CYCLE)] for i in range(p - 2))


def stance_pass_time(mass, stiffness, damping, max_force, length, duration, distance,
                     dt=FREE_STEP_DT, limit=20.0):
    """When a braced pedestrian's body, at rest on its anchor, passes ``distance`` along a
    cubic step of its anchor of ``length`` lasting ``duration`` (no contact on the way).

    The same free dynamics as the planar backend's stance (:func:`jaxslide.model.planar.
    pedestrian_forces` with the anchor of :func:`jaxslide.model.planar.anchor`, along the
    step's line): f = s / √(1 + s² / f_max²) with s = k (a - x) + c (ȧ - ẋ), integrated by
    semi-implicit Euler at ``dt``, the crossing interpolated linearly within a step.

    mass [kg], stiffness [N/m], damping [N·s/m], max_force [N], length [m], duration [s],
    distance [m] (< the largest excursion): (M,) arrays → (M,) time from the step's start [s].
    Raises ValueError where a body has not passed ``distance`` within ``limit`` seconds.
    """
    mass, stiffness, damping, max_force, length, duration, distance = (
        np.asarray(a, float) for a in (mass, stiffness, damping, max_force, length, duration,
                                       distance))
    x = np.zeros_like(length)
    v = np.zeros_like(length)
    passed = np.full(length.shape, np.nan)
    for k in range(math.ceil(limit / dt)):
        if not np.isnan(passed).any():
            break
        u = np.clip(k * dt / duration, 0.0, 1.0)
        home = u * u * (3.0 - 2.0 * u) * length
        home_velocity = 6.0 * u * (1.0 - u) / duration * length
        stance = stiffness * (home - x) + damping * (home_velocity - v)
        v = v + dt * stance / np.sqrt(1.0 + (stance / max_force) ** 2) / mass
        x_new = x + dt * v
        now = np.isnan(passed) & (x_new >= distance)
        passed = np.where(now, (k + (distance - x) / np.maximum(x_new - x, 1e-12)) * dt, passed)
        x = x_new
    if np.isnan(passed).any():
        raise ValueError(f"a braced pedestrian never passes {distance[np.isnan(passed)][0]} m "
                         f"of a {length[np.isnan(passed)][0]} m step within {limit} s")
    return passed


def generate_crowd_scenarios(config: ScenarioConfig) -> Scenarios:
    """Draw ``config.count`` crowd scenarios (``config.family == "crowd"``) from
    ``config.seed``; see :func:`build_crowd_scenarios`."""
    rng = np.random.default_rng(config.seed)
    n, p = config.count, 1 + config.crowd_size
    speed, angle, ped_types = _draw_speeds_angles_types(rng, config, n, p)
    adversary = rng.random(n) < config.adversary_fraction
    contact_distance = rng.uniform(*config.contact_distance_range, size=n)
    side_distance = rng.uniform(*ADVERSARY_SIDE_RANGE, size=n)
    screen_gap = rng.uniform(*SCREEN_GAP_RANGE, size=n)
    walk_speed = rng.uniform(*config.walking_speed_range, size=(n, p))
    placement = rng.uniform(0.0, 1.0, size=(n, p, 2))
    side = rng.choice([-1.0, 1.0], size=(n, p))
    jitter = config.jitter * rng.uniform(-1.0, 1.0, size=(n, p))
    friction = rng.uniform(*config.friction_range, size=n)
    offset = rng.normal(size=(n, 6))
    keys = rng.integers(0, 2**32, size=(n, 2), dtype=np.uint32)
    return build_crowd_scenarios(
        speed=speed, angle=angle, adversary=adversary, ped_types=ped_types,
        contact_distance=contact_distance, side_distance=side_distance, screen_gap=screen_gap,
        walk_speed=walk_speed, placement=placement, side=side, jitter=jitter,
        friction=friction, offset=offset, keys=keys,
        attractor_distance=config.attractor_distance, step_speed=config.adversarial_step_speed)


def build_crowd_scenarios(*, speed, angle, adversary, ped_types, contact_distance,
                          side_distance, screen_gap, walk_speed, placement, side, jitter,
                          friction, offset, keys, attractor_distance=7.0,
                          step_speed=2.0) -> Scenarios:
    """Place a crowd (the paper's integrated experiment) around the robot's straight path.

    The robot starts at the origin heading +x at ``speed`` v towards the attractor at
    ``attractor_distance`` A; T = A / v is its straight run. Roles (:func:`crowd_roles`):

    - **target** (0) meets the bumper at ``angle`` γ₀ at t_c = max(d / v, t_pass +
      ADVERSARY_HIDDEN_TIME), d = ``contact_distance``: its centre is then at
      ``c = b + (r_b + r_p) n(γ₀)``, b the bumper centre of the straight-driving robot.
      Where ``adversary``: it stands ``side_distance`` to the side of c (the side of γ₀),
      braced, invisible to the planner, and steps across the path at ``step_speed`` (the
      anchor's mean speed) towards a point beyond c (c at ADVERSARY_MEET_FRACTION of the
      step), starting when its body (:func:`stance_pass_time`) then passes c at t_c.
      Otherwise: a visible walker crossing perpendicularly at its walking speed, at c at t_c.
    - **screen** (1) stands on the line of sight from the robot's start to the adversary's
      start, its legs ``screen_gap`` in front of the adversary's, turned towards the robot's
      line of sight when the step starts by as much as keeps the first line within
      SCREEN_COVER of its radius (it hides the adversary from the start until it steps
      out). Without an adversary: the same place, a standing bystander.
    - **crosser**: walks perpendicular to the path (from side ``side``) at its walking
      speed w and crosses it ahead of the straight-driving robot with at least
      CROSS_CLEARANCE between bumper and legs while it is in the robot's corridor, at a
      time in [0.1 T, T] (placement[..., 0] the extra lead, [..., 1] the time).
    - **counterflow**: walks towards the robot (−x) at w, ``side`` of the path at a lateral
      offset in CROWD_LATERAL_RANGE, passing the robot at a time in [0.2 T, 0.9 T].
    - **bystander**: stands ``side`` of the path at a lateral offset in CROWD_LATERAL_RANGE,
      1 m to A − 0.5 m ahead.

    speed, angle, contact_distance [m], side_distance [m], screen_gap [m], friction: (N,);
    adversary: (N,) bool;  ped_types: (N, P) int, P ≥ 2;  walk_speed [m/s], side (±1),
    jitter: (N, P);  placement: (N, P, 2) uniform draws in [0, 1];  offset: (N, 6);
    keys: (N, 2) uint32. Behaviour: "adversarial" where ``adversary``, else "walking".
    """
    speed = np.asarray(speed, float)
    angle = np.asarray(angle, float)
    adversary = np.asarray(adversary, bool)
    n, p = ped_types.shape
    roles = crowd_roles(p)
    cols = _pedestrian_columns(ped_types, jitter)
    radius = cols["radius"]
    run = attractor_distance / speed

    # The adversary's step, and when its body passes the meeting point.
    sigma = np.sign(angle + 1e-9)
    length = side_distance / ADVERSARY_MEET_FRACTION
    duration = length / step_speed
    t_pass = stance_pass_time(cols["mass"][:, 0], cols["stance_stiffness"][:, 0],
                              cols["stance_damping"][:, 0], cols["braced_force"][:, 0],
                              length, duration, side_distance)
    t_c = np.maximum(contact_distance / speed, t_pass + ADVERSARY_HIDDEN_TIME)
    reach = QOLO_BUMPER_RADIUS + radius[:, 0]
    meet = np.stack([speed * t_c + QOLO_BUMPER_OFFSET + reach * np.cos(angle),
                     reach * np.sin(angle)], -1)
    lateral = np.stack([np.zeros(n), sigma], -1)  # unit vector towards the adversary's side
    hidden = meet + side_distance[:, None] * lateral

    position = np.zeros((n, p, 2))
    velocity = np.zeros((n, p, 2))
    step = np.zeros((n, p, 2))
    step_time = np.zeros((n, p))
    step_duration = np.full((n, p), 0.5)
    is_walker = np.zeros((n, p), bool)

    walk0 = -walk_speed[:, 0, None] * lateral
    position[:, 0] = np.where(adversary[:, None], hidden, meet - walk0 * t_c[:, None])
    velocity[:, 0] = np.where(adversary[:, None], 0.0, walk0)
    step[:, 0] = np.where(adversary[:, None], -length[:, None] * lateral, 0.0)
    step_time[:, 0] = np.where(adversary, t_c - t_pass, 0.0)
    step_duration[:, 0] = np.where(adversary, duration, 0.5)
    is_walker[:, 0] = ~adversary

    # The screen: between the adversary and the robot's lines of sight from its start and
    # from where it is when the step starts.
    gap = radius[:, 0] + radius[:, 1] + screen_gap
    back_start = np.arctan2(-hidden[:, 1], -hidden[:, 0])
    seen_from = speed * (t_c - t_pass)
    back_step = np.arctan2(-hidden[:, 1], seen_from - hidden[:, 0])
    turn = np.angle(np.exp(1j * (back_step - back_start)))
    cover = np.arcsin(np.minimum(SCREEN_COVER * radius[:, 1] / gap, 1.0))
    heading = back_start + np.sign(turn) * np.minimum(np.abs(turn) / 2.0, cover)
    position[:, 1] = hidden + gap[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)

    for i, role in enumerate(roles[2:], start=2):
        w, s, u = walk_speed[:, i], side[:, i], placement[:, i]
        if role == "crosser":
            corridor = QOLO_BUMPER_RADIUS + radius[:, i] + CROSS_CLEARANCE
            lead = corridor * (1.0 + speed / w) + CROSS_EXTRA_LEAD * u[:, 0]
            latest = np.maximum((attractor_distance - QOLO_BUMPER_OFFSET - lead) / speed,
                                0.1 * run)
            t_cross = 0.1 * run + u[:, 1] * (np.minimum(latest, run) - 0.1 * run)
            x_cross = speed * t_cross + QOLO_BUMPER_OFFSET + lead
            velocity[:, i] = np.stack([np.zeros(n), -s * w], -1)
            position[:, i] = np.stack([x_cross, s * w * t_cross], -1)
            is_walker[:, i] = True
        elif role == "counterflow":
            offset_y = s * (CROWD_LATERAL_RANGE[0]
                            + u[:, 0] * (CROWD_LATERAL_RANGE[1] - CROWD_LATERAL_RANGE[0]))
            t_meet = (0.2 + 0.7 * u[:, 1]) * run
            velocity[:, i] = np.stack([-w, np.zeros(n)], -1)
            position[:, i] = np.stack([QOLO_BUMPER_OFFSET + (speed + w) * t_meet, offset_y], -1)
            is_walker[:, i] = True
        else:  # bystander
            offset_y = s * (CROWD_LATERAL_RANGE[0]
                            + u[:, 1] * (CROWD_LATERAL_RANGE[1] - CROWD_LATERAL_RANGE[0]))
            ahead = 1.0 + u[:, 0] * (attractor_distance - 1.5)
            position[:, i] = np.stack([ahead, offset_y], -1)

    visible = np.ones((n, p))
    visible[:, 0] = np.where(adversary, 0.0, 1.0)
    behaviour = np.where(adversary, BEHAVIOURS.index("adversarial"), BEHAVIOURS.index("walking"))
    return _as_scenarios(
        speed=speed, angle=angle, attractor_distance=attractor_distance, position=position,
        velocity=velocity, cols=cols, is_walker=is_walker, step=step, step_time=step_time,
        step_duration=step_duration, visible=visible, ped_types=ped_types, behaviour=behaviour,
        friction=friction, offset=offset, keys=keys)
