"""NumPy-only runtime for the robot (no JAX).

``jaxslide_runtime.sliding_ds`` is the 200 Hz controller that runs on Qolo: the float64 NumPy
twin of the exact mode of ``jaxslide.control.sliding_ds.controller_step`` (all four controller
kinds), checked against it by ``tests/test_runtime_parity.py``. Nothing under ``deploy/``
imports JAX.
"""

from jaxslide_runtime.sliding_ds import (
    AdmittanceGains,
    BumperGeometry,
    ContactEstimate,
    ControllerParams,
    ControllerState,
    RobotLimits,
    SlidingDSGains,
    controller_step,
    estimate_contact,
    init_controller_state,
)

__all__ = [
    "AdmittanceGains",
    "BumperGeometry",
    "ContactEstimate",
    "ControllerParams",
    "ControllerState",
    "RobotLimits",
    "SlidingDSGains",
    "controller_step",
    "estimate_contact",
    "init_controller_state",
]
