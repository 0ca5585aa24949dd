"""Field checks for the config boundary: each failure names the field, the value and the
allowed range or choices (STYLE.md rule 4). The ranges themselves are in
:mod:`jaxslide.ranges`."""

from __future__ import annotations

import math
import zipfile

import numpy as np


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


def check_numbers(section, table, ranges):
    """Every field of ``table`` checked against ``ranges``: name → (lo, hi, integer);
    unknown fields are errors. Returns the values, floats where not integer."""
    check_unknown(section, table, ranges)
    out = {}
    for name, value in table.items():
        lo, hi, integer = ranges[name]
        out[name] = check_number(section, name, value, lo, hi, integer=integer)
        if not integer:
            out[name] = float(out[name])
    return out


def check_fields(section, obj, ranges, names=None):
    """The scalar attributes ``names`` (default: all of ``ranges``) of ``obj`` each within
    its :class:`~jaxslide.ranges.Range`."""
    for name in ranges if names is None else names:
        check_number(section, name, getattr(obj, name), *ranges[name])


def check_entries(section, name, values, lo, hi, integer=False):
    """Every entry of the sequence ``values`` in [lo, hi]; errors name ``name[i]``."""
    for i, v in enumerate(values):
        check_number(section, f"{name}[{i}]", v, lo, hi, integer=integer)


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


def check_range(section, name, value, lo, hi, integer=False):
    """A pair [low, high] with lo ≤ low ≤ high ≤ hi."""
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ConfigError(f"{section}.{name}: expected [low, high] within [{lo}, {hi}], "
                          f"got {value!r}")
    check_entries(section, name, value, lo, hi, integer)
    if value[0] > value[1]:
        raise ConfigError(f"{section}.{name} = {list(value)}: low must not exceed high")


def check_weights(section, name, weights, n, lo, hi, integer=False):
    """n weights in [lo, hi] (lo ≥ 0), not all zero."""
    if len(weights) != n:
        raise ConfigError(f"{section}.{name}: expected {n} weights, got {len(weights)}")
    check_entries(section, name, weights, lo, hi, integer)
    if sum(weights) <= 0:
        raise ConfigError(f"{section}.{name}: weights must not all be zero")


def load_failure(e: Exception) -> str:
    """The reason NumPy gave for not loading a file, as ``": reason"``, or ``""`` where that
    reason is its advice to unpickle the file (which it gives for anything that is not a
    NumPy file: never the advice to follow with a file of unknown origin)."""
    text = str(e)
    return "" if "pickle" in text else f": {text}"


def read_npz(path, what: str, error: type = ValueError) -> dict:
    """Every array of the ``.npz`` file ``path`` (no pickles). A file that cannot be read —
    not a zip, truncated, corrupted — raises ``error`` naming the file as ``not {what}``."""
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise ValueError("a single .npy array, not an .npz archive")
        with data:
            return {k: data[k] for k in data.files}
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise error(f"{path}: not {what}{load_failure(e)}") from None
