"""Field checks for the config boundary: each failure names the field, the value and the
allowed range or choices (STYLE.md rule 4)."""

from __future__ import annotations

import math


class ConfigError(ValueError):
    """A config field is missing, of the wrong type or out of its allowed range."""


def check_unknown(section: str, table: dict, known) -> None:
    """Unknown keys are errors: a typo must not silently fall back to a default."""
    extra = sorted(set(table) - set(known))
    if extra:
        raise ConfigError(f"{section}: unknown field(s) {extra}; known fields: {sorted(known)}")


def check_number(section, name, value, lo, hi, integer=False):
    """A finite number (an integer if `integer`) in [lo, hi]; returns it."""
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type or (not integer and not math.isfinite(value)):
        kind = "an integer" if integer else "a number"
        raise ConfigError(f"{section}.{name}: expected {kind} in [{lo}, {hi}], got {value!r}")
    if not lo <= value <= hi:
        raise ConfigError(f"{section}.{name} = {value} is outside the allowed range [{lo}, {hi}]")
    return value


def check_choice(section, name, value, allowed):
    """One of `allowed`; returns it."""
    if value not in allowed:
        raise ConfigError(f"{section}.{name} = {value!r} is not one of {list(allowed)}")
    return value


def check_choices(section, name, values, allowed):
    """A non-empty list, each entry one of `allowed`."""
    if not values:
        raise ConfigError(f"{section}.{name}: give at least one of {list(allowed)}")
    for v in values:
        check_choice(section, name, v, allowed)


def check_range(section, name, value, lo, hi):
    """A pair [low, high] with lo ≤ low ≤ high ≤ hi."""
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ConfigError(f"{section}.{name}: expected [low, high] within [{lo}, {hi}], "
                          f"got {value!r}")
    check_number(section, f"{name}[0]", value[0], lo, hi)
    check_number(section, f"{name}[1]", value[1], lo, hi)
    if value[0] > value[1]:
        raise ConfigError(f"{section}.{name} = {list(value)}: low must not exceed high")


def check_weights(section, name, weights, n):
    """n non-negative weights, not all zero."""
    if len(weights) != n:
        raise ConfigError(f"{section}.{name}: expected {n} weights, got {len(weights)}")
    for i, w in enumerate(weights):
        check_number(section, f"{name}[{i}]", w, 0.0, 1e6)
    if sum(weights) <= 0:
        raise ConfigError(f"{section}.{name}: weights must not all be zero")
