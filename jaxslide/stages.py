"""The named stages of the rollout and their registries: the physics backend
(:mod:`jaxslide.model.backend`), the high-level planner (:mod:`jaxslide.control.planner`) and
the contact estimator (:mod:`jaxslide.estimation.estimators`).

``SimConfig`` names one of each; :func:`check_stages` validates the names and the parameter
types of ``SimParams`` once, before anything is traced. Adding a stage: one new file that
defines it, and one line here (in :data:`LAZY_BACKENDS` for a backend whose module is a heavy
import, such as MJX's: it is imported when first named).
"""

from __future__ import annotations

import importlib

from jaxslide.control import linear_ds, modulated_ds, velocity_obstacle
from jaxslide.control.planner import Planner
from jaxslide.estimation.estimators import ESTIMATORS, check_estimator_weights, get_estimator
from jaxslide.model import planar
from jaxslide.model.backend import Backend

BACKENDS: dict[str, Backend] = {
    "planar": planar.BACKEND,
}

PLANNERS: dict[str, Planner] = {
    "linear_ds": linear_ds.PLANNER,
    "modulated_ds": modulated_ds.PLANNER,
    "vo_assist": velocity_obstacle.PLANNER,
}


def _lookup(kind: str, registry: dict, name: str):
    if name not in registry:
        raise ValueError(f"{kind} must be one of {sorted(registry)}, got {name!r}")
    return registry[name]


#: Backends whose module is imported on first use (MuJoCo is a heavy import).
LAZY_BACKENDS = {"mjx": "jaxslide.model.mjx_backend"}


def backend_names() -> list[str]:
    """Every backend's name, the lazily imported ones included."""
    return sorted(set(BACKENDS) | set(LAZY_BACKENDS))


def get_backend(name: str) -> Backend:
    if name not in backend_names():
        raise ValueError(f"backend must be one of {backend_names()}, got {name!r}")
    if name not in BACKENDS:
        BACKENDS[name] = importlib.import_module(LAZY_BACKENDS[name]).BACKEND
    return BACKENDS[name]


def backend_of(config) -> Backend:
    """The backend a SimConfig names: ``config.backend``, with the robot MJCF file
    ``config.mjcf`` for ``mjx`` (empty: Qolo's generated model)."""
    backend = get_backend(config.backend)
    if config.mjcf:
        return importlib.import_module(LAZY_BACKENDS["mjx"]).backend_for(config.mjcf)
    return backend


def get_planner(name: str) -> Planner:
    return _lookup("planner", PLANNERS, name)


__all__ = ["BACKENDS", "LAZY_BACKENDS", "PLANNERS", "ESTIMATORS", "backend_names", "get_backend",
           "backend_of",
           "get_planner", "get_estimator", "check_names", "check_stages"]


def check_names(backend: str, planner: str, estimator: str) -> None:
    """Raise a clear error for a stage name that is not registered."""
    get_backend(backend)
    get_planner(planner)
    get_estimator(estimator)


def check_stages(config, params) -> None:
    """Raise a clear error, before tracing, when ``params`` (SimParams) does not suit the
    stages ``config`` (SimConfig) names: the plant, planner and estimator parameter types."""
    for kind, stage, value, field in (
            ("backend", backend_of(config), params.plant, "plant"),
            ("planner", get_planner(config.planner), params.planner, "planner")):
        if not isinstance(value, stage.params_type):
            raise ValueError(f"{kind} {getattr(config, kind)!r} needs SimParams.{field} to be "
                             f"{stage.params_type.__name__}, got {type(value).__name__}")
    check = backend_of(config).check
    if check is not None:
        check(params.plant)
    check_estimator_weights(config.estimator, params.estimator)
