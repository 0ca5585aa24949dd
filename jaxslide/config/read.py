"""The one reader of config files: TOML bytes on disk → a dict, or one ConfigError line that
names the file; and of the JSON objects a run folder holds (its config.json, gains.json,
report.json)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any, Callable, TypeVar

from jaxslide.validate import ConfigError

T = TypeVar("T")


def read_toml(path: str | Path) -> dict[str, Any]:
    """The top-level table of the TOML file ``path``.

    Every way a file can fail to be a config — missing, a directory, unreadable, not UTF-8
    text (a binary file), a TOML syntax error (the message gives the line and column) —
    raises :class:`ConfigError` with the path in front, so that the command line prints one
    line instead of a traceback.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, not a config file") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the config file: {e.strerror or e}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a TOML text file (byte {data[e.start]:#04x} at offset "
                          f"{e.start} is not UTF-8)") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def read_json_object(path: str | Path, what: str) -> dict[str, Any]:
    """The JSON object in ``path`` (``what`` names the file in the errors: "tuning report"),
    or one ConfigError line: unreadable, not JSON, or not an object."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: not a readable {what} ({e})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a {what} is a JSON object, got {type(data).__name__}")
    return data


def load(path: str | Path, parse: Callable[..., T], **kwargs) -> T:
    """``parse(read_toml(path), **kwargs)``, with the path in front of any ConfigError."""
    table = read_toml(path)
    try:
        return parse(table, **kwargs)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def sub_table(table: dict[str, Any], key: str, section: str) -> dict[str, Any]:
    """``table[key]`` (empty if absent), which must itself be a table: ``gains = 3`` where
    ``[controller.gains]`` belongs is an error naming ``section.key``, not a TypeError."""
    value = table.get(key, {})
    if not isinstance(value, dict):
        name = f"{section}.{key}" if section else key
        raise ConfigError(f"[{name}] must be a table, got {value!r}")
    return dict(value)


def as_float(value):
    """A TOML integer for a float field (``horizon = 10``) as a float; anything else is left
    for the range check to report."""
    return float(value) if isinstance(value, int) and not isinstance(value, bool) else value
