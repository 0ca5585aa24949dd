"""Qolo's constants, defined once: read by the runtime and by the JAX package (SPEC §1, §4, §10).

This module is plain Python (no NumPy, no JAX), so the robot's runtime and the simulator read
the same numbers: the bumper geometry, the command limits, the drive and its DAC, the loop
rate, and the sliding DS's default gains and tunable ranges. A number changed here changes in
both.

Sources: the paper (Paez-Granados, Gupta, Billard, ICRA 2022) for the gains and the geometry,
and the public Qolo control code (qolo_ros, ``qolo_control``) for the drive, the limits and
the DAC (SPEC §1, §10).
"""

from __future__ import annotations

import math

# ---------------------------------------------------------------------------------------------
# Loop
# ---------------------------------------------------------------------------------------------

#: Control rate of Qolo's loop [Hz] and its period T_s [s].
CONTROL_RATE = 200.0
CONTROL_PERIOD = 1.0 / CONTROL_RATE

# ---------------------------------------------------------------------------------------------
# Bumper and sensor (SPEC §1, §2)
# ---------------------------------------------------------------------------------------------

#: Bumper arc radius r_b [m] and the x-offset l of the bumper centre (and the F/T sensor) from
#: the axle midpoint in R [m].
BUMPER_RADIUS = 0.33
BUMPER_OFFSET = 0.2425

#: Below this force magnitude A = √(F_xS² + F_yS²) [N] the contact location is undefined.
LOCATION_FORCE_THRESHOLD = 1e-3

#: The Jacobian inverse uses c_x ≥ this fraction of the bumper offset l: c_x = l + r_b cos γ
#: is positive on the whole arc, and the floor keeps J⁻¹ finite for a corrupted γ.
CX_FLOOR_FRACTION = 0.05

#: Sensor frame S in robot frame R (SPEC §1): x_S = -y_R, y_S = -x_R, z_S = -z_R. The rows
#: are the S axes written in R, so this matrix maps R-coordinates to S-coordinates.
SENSOR_FRAME = "x_S = -y_R, y_S = -x_R, z_S = -z_R"
SENSOR_AXES_IN_ROBOT = ((0.0, -1.0, 0.0), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0))
#: Order of the six wrench channels of a sensor sample.
WRENCH_CHANNELS = ("F_x", "F_y", "F_z", "M_x", "M_y", "M_z")

# ---------------------------------------------------------------------------------------------
# Command limits (SPEC §1; user level of the public Qolo code)
# ---------------------------------------------------------------------------------------------

MIN_SPEED = -0.7  # [m/s]
MAX_SPEED = 1.5  # [m/s]
#: Drive-level turn-rate limit [rad/s]; the user level is this divided by 3.5.
DRIVE_MAX_TURN_RATE = 4.124
MAX_TURN_RATE = DRIVE_MAX_TURN_RATE / 3.5  # [rad/s]
MAX_ACCELERATION = 2.0  # [m/s²]
MAX_ANGULAR_ACCELERATION = 7.35  # [rad/s²]

LIMITS = {
    "min_speed": MIN_SPEED,
    "max_speed": MAX_SPEED,
    "max_turn_rate": MAX_TURN_RATE,
    "max_acceleration": MAX_ACCELERATION,
    "max_angular_acceleration": MAX_ANGULAR_ACCELERATION,
}

# ---------------------------------------------------------------------------------------------
# Drive and DAC (SPEC §1, §10; public Qolo control code)
# ---------------------------------------------------------------------------------------------

WHEEL_RADIUS = 0.152  # [m]
HALF_TRACK = 0.274  # [m], half the distance between the wheels
GEAR_RATIO = 12.64  # motor turns per wheel turn
MAX_MOTOR_RPM = 1200.0  # [rpm]
DAC_FULL_SCALE_MV = 5000.0  # [mV], the speed channels' full scale (= MAX_MOTOR_RPM)
DAC_MAX_MV = 4900.0  # [mV], the cap on a speed channel

#: Wheel angular speed [rad/s] → motor speed [rpm].
RPM_PER_WHEEL_RAD_S = GEAR_RATIO * 60.0 / (2.0 * math.pi)

# ---------------------------------------------------------------------------------------------
# The sliding DS's gains (SPEC §4)
# ---------------------------------------------------------------------------------------------

#: The paper's gains (SPEC §4 defaults; F_r, the hysteresis release, is jaxslide's).
PAPER_GAINS = {
    "virtual_mass": 2.0,  # M [kg]
    "tangential_damping": 0.0,  # λ_t [kg/s]
    "normal_damping": 0.5,  # λ_n [kg/s]
    "force_limit": 45.0,  # F_n [N]
    "activation_force": 15.0,  # F_a [N]
    "max_contact_speed": 0.5,  # ξ_max [m/s]
    "release_force": 10.0,  # F_r [N]
}

#: The tunable range (lo, hi) of each gain (SPEC §4); on top of these F_r ≤ F_a ≤ F_n.
GAIN_RANGES = {
    "virtual_mass": (0.2, 20.0),
    "tangential_damping": (0.0, 10.0),
    "normal_damping": (0.0, 10.0),
    "force_limit": (10.0, 65.0),
    "activation_force": (5.0, 40.0),
    "max_contact_speed": (0.1, 1.0),
    "release_force": (0.0, 40.0),
}

#: Units of the gains, for tables, logs and messages.
GAIN_UNITS = {"virtual_mass": "kg", "tangential_damping": "kg/s", "normal_damping": "kg/s",
              "force_limit": "N", "activation_force": "N", "max_contact_speed": "m/s",
              "release_force": "N"}

#: Admittance baseline defaults: M_a [kg], D_a [N·s/m].
ADMITTANCE_MASS = 10.0
ADMITTANCE_DAMPING = 150.0

# ---------------------------------------------------------------------------------------------
# The DAC boards and their wiring (SPEC §10). Source: the public Qolo control code,
# github.com/DrDiegoPaez/qolo_ros at commit 6d11288 (2023-01-13):
# qolo_package/src/qolo_control_node.py (transformTo_Lowevel, write_DA, exit, enable_mbed, the
# emergency branch of the main loop) and qolo_package/src/ADDA/{ADDA,DAC8532}.py (two Waveshare
# High-Precision AD/DA boards, each with a TI DAC8532, on one SPI bus).
# ---------------------------------------------------------------------------------------------

#: The four DAC outputs, indexed by the channel number of the code's ``ADDA.SetChannel(k, mV)``:
#: k = 0, 1 are outputs A, B of board 0; k = 2, 3 are outputs A, B of board 1.
DAC_CHANNELS = ("left_speed", "right_speed", "left_direction", "right_direction")
#: A speed channel at zero speed [mV] (``ZERO_LW = ZERO_RW = 0``; earlier revisions drove a
#: bipolar speed around 2590 mV, without direction channels).
DAC_SPEED_ZERO_MV = 0.0
#: A direction channel: forward (the code's ``else`` branch: the wheel's command ≥ 0), reverse
#: (command < 0), and off (what ``exit`` and the emergency branch write: the drive disabled).
DAC_DIRECTION_FORWARD_MV = 5000.0
DAC_DIRECTION_REVERSE_MV = 2500.0
DAC_DIRECTION_OFF_MV = 0.0
#: DAC8532 reference [mV] and largest 16-bit code: code = int(mV · 65535 / 5000) (truncated).
DAC_VREF_MV = 5000.0
DAC_CODE_MAX = 65535
#: The SPI bus of the DAC boards: spidev bus 1, device 0, mode 1 (CPOL 0, CPHA 1: the DAC8532
#: latches on the falling clock edge), 20 kHz in the code. The code selects each board's DAC
#: with a GPIO (mraa header pins 16 and 32), not with the bus's own chip select.
DAC_SPI_BUS = 1
DAC_SPI_DEVICE = 0
DAC_SPI_MODE = 1
DAC_SPI_MAX_SPEED_HZ = 20_000
DAC_CHIP_SELECT_PINS = (16, 32)
