"""Physical parameters of the planar robot–bumper–pedestrian model (SPEC §6).

Values are physically motivated and documented one by one; they are *model* parameters,
not the controller's gains. Pedestrian properties live in the scenario (they vary per
scenario: adult/child, braced/walking/adversarial).
"""

from __future__ import annotations

from jaxslide.geometry import BumperGeometry
from jaxslide.pytree import pytree_dataclass

#: ISO/TS 15066 (Annex A) body-model values for the lower leg (shin) and thigh.
ISO_SHIN_STIFFNESS = 60e3  # effective spring constant [N/m] (60 N/mm)
ISO_THIGH_STIFFNESS = 50e3  # [N/m] (50 N/mm)
ISO_LEG_EFFECTIVE_MASS = 75.0  # [kg]
ISO_LOWER_LEG_QUASI_STATIC_LIMIT = 130.0  # permissible quasi-static force [N]
ISO_LOWER_LEG_TRANSIENT_LIMIT = 260.0  # transient contact: twice the quasi-static value [N]


@pytree_dataclass
class RobotBody:
    """Qolo as a planar rigid body on two driven wheels (no lateral slip).

    mass: () chassis mass [kg] (45 kg without rider, paper);  rider_mass: () [kg] (~73 with one)
    yaw_inertia: () about the axle midpoint [kg·m²] (45 kg box of 0.6 × 0.6 m, rounded up)
    """

    mass: float = 45.0
    rider_mass: float = 0.0
    yaw_inertia: float = 4.0


@pytree_dataclass
class WheelServo:
    """Wheel drives as PI velocity servos with finite bandwidth and smooth saturation.

    Demanded acceleration u = k_v e + k_i ∫e (e = v_cmd - v), applied as the drive force
    F = F_max tanh(m u / F_max); likewise for yaw with k_ω, k_iω, τ_max. Back-calculation
    anti-windup bleeds the integral while saturated (İ = e + c_aw (F/m - u) / k_v). An impact
    thus decelerates the robot and the servo pushes back up to F_max; the integral removes
    the steady-state velocity error a pure P servo has while pushing against a contact.

    speed_bandwidth: () k_v [1/s];  turn_bandwidth: () k_ω [1/s]
    max_drive_force: () F_max [N] (120: both hub motors' current limit, ≈ 2.7 m/s² for
        45 kg, above the 2 m/s² command limit)
    max_drive_torque: () τ_max [N·m]
    speed_integral_gain, turn_integral_gain: () k_i, k_iω [1/s²] (40: PI zero at
        k_i/k_v ≈ 2.7 rad/s, well below the 15 rad/s bandwidth, as in a wheel-drive velocity
        loop; the integral removes the steady error a P servo keeps while pushing)
    windup_gain: () c_aw [-] (1: the integral alone saturates at the force limit)
    """

    speed_bandwidth: float = 15.0
    turn_bandwidth: float = 15.0
    max_drive_force: float = 120.0
    max_drive_torque: float = 60.0
    speed_integral_gain: float = 40.0
    turn_integral_gain: float = 40.0
    windup_gain: float = 1.0


@pytree_dataclass
class ContactModel:
    """Compliant normal contact with smooth onset and regularised Coulomb friction.

    f_n = k δ_s (1 + β δ̇)_+, δ_s = w softplus(δ / w), k = series(k_body, k_padding):
    a Hunt–Crossley-type force that is zero out of contact, rises smoothly at the onset
    and is never pulling. Friction f_t = -μ f_n tanh(v_t / ε), with the Coulomb μ of the
    scenario (``Scenarios.friction``: it varies with the pedestrian's clothing).

    padding_stiffness: () bumper padding + shell [N/m];  damping_ratio: () β [s/m]
    onset_width: () w [m];  friction_speed: () ε [m/s]
    """

    padding_stiffness: float = 4.0e3
    damping_ratio: float = 3.0
    onset_width: float = 1e-3
    friction_speed: float = 0.02


@pytree_dataclass
class BumperSensor:
    """Bumper passive compliance and the 6-axis F/T sensor (SPEC §6).

    The shell is carried by the sensor and, in parallel, by padding and spring-loaded
    screws. The fraction of the contact force that bypasses the sensor grows towards the
    sides of the arc (the screws sit there) and with force (the padding stiffens):

        α(γ, f) = α_0 + α_side sin²γ + α_stiff tanh(f / f_stiff)

    The moment is bypassed more strongly off-centre (α_moment sin²γ), which biases the
    rigid-model contact angle. The transmitted wrench then passes a first-order lag τ
    (shell on padding: fast force changes are partly absorbed), cross-talk leaks into
    F_z, M_x, M_y, and the sensor adds a constant offset and white noise. A contact at
    height h above the sensor origin adds the lever-arm moments M_xS = h F_yS,
    M_yS = -h F_xS of the lagged transmitted force (z_S points down, SPEC §1).

    shell_mass: () [kg] (0.9 kg ABS shell, paper)
    bypass_base, bypass_side, bypass_stiffening: () α_0, α_side, α_stiff [-]
    stiffening_force: () f_stiff [N];  bypass_moment: () α_moment [-]
    lag: () τ [s];  crosstalk: () fraction of f_n seen on F_z, M_x/r_b, M_y/r_b [-]
    force_noise: () [N];  moment_noise: () [N·m];  offset_scale: () offset std [N, N·m]
    contact_height: () height h of a pedestrian's shin contact above the sensor origin,
        along z_R [m] (0: the shell is a band at the sensor's height and the shin meets its
        middle; the calibration grid of SPEC §8 spans -0.05 … 0.10 m around it)
    """

    shell_mass: float = 0.9
    bypass_base: float = 0.10
    bypass_side: float = 0.20
    bypass_stiffening: float = 0.15
    stiffening_force: float = 150.0
    bypass_moment: float = 0.3
    lag: float = 0.01
    crosstalk: float = 0.05
    force_noise: float = 0.5
    moment_noise: float = 0.05
    offset_scale: float = 3.0
    contact_height: float = 0.0


@pytree_dataclass
class PedestrianModel:
    """Corrections to the pedestrians the scenario generator draws: each a factor on one
    array of every scenario's pedestrians (``Scenarios``), applied inside the rollout
    (:func:`jaxslide.model.scenarios.with_pedestrian_model`), so that a calibration can
    identify, the tuner vary and the sensitivity study differentiate them. 1 (the default)
    leaves the generator's values (``PEDESTRIAN_BODY``, SPEC §6) as they are, bit for bit.

    stance_stiffness, stance_damping: () factors on the stance's spring [N/m] and damper
        [N·s/m] (``ped_stance_stiffness``, ``ped_stance_damping``)
    max_force: () factor on the largest stance force (``ped_max_force``: the braced force of
        a braced person, the walking force of a walker) [N]
    body_stiffness: () factor on the leg's contact stiffness (``ped_body_stiffness``) [N/m]
    friction: () factor on the bumper–clothing Coulomb friction (``friction``) [-]
    """

    stance_stiffness: float = 1.0
    stance_damping: float = 1.0
    max_force: float = 1.0
    body_stiffness: float = 1.0
    friction: float = 1.0


@pytree_dataclass
class PlantParams:
    """All physical parameters of the planar backend (and the pedestrians' corrections)."""

    robot: RobotBody = RobotBody()
    servo: WheelServo = WheelServo()
    contact: ContactModel = ContactModel()
    sensor: BumperSensor = BumperSensor()
    geometry: BumperGeometry = BumperGeometry()
    pedestrian: PedestrianModel = PedestrianModel()
