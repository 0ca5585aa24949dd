"""jaxslide-runtime: the sliding-DS contact controller as it runs on Qolo (NumPy and pyserial
only; nothing here imports JAX, Flax, optax or jaxslide).

- :mod:`.qolo`: Qolo's constants, defined once (the JAX package reads them too);
- :mod:`.bundle`: the export bundle's format and its checking loader (``jaxslide export``
  writes it);
- :mod:`.runtime`: ``Runtime(bundle).step(raw_wrench, nominal, now) -> WheelCommand``;
- :mod:`.sliding_ds`, :mod:`.lstm`: the law (the float64 twin of the simulator's exact mode,
  ``tests/test_runtime_parity.py``) and the LSTM estimator;
- :mod:`.interfaces`, :mod:`.drivers`, :mod:`.nominal`, :mod:`.clock`: the devices behind
  small interfaces (Rokubi serial, Qolo's DAC, nominal-command sources, clocks);
- :mod:`.loop`, :mod:`.log`, :mod:`.cli`: the 200 Hz loop, its log, the ``jaxslide-runtime``
  command.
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
