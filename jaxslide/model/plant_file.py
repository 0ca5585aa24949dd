"""Plant files: a :class:`~jaxslide.model.params.PlantParams` as JSON, whole or in part.

A calibration writes what it identified (``jaxslide calibrate plant`` a ``plant.json``, the
sensor fit a ``sensor.json``) and every command reads it back with ``--plant FILE`` (or a
config's ``[plant]`` table, below). The format is plain JSON, no pickle::

    {"format": "jaxslide-plant", "version": 1,
     "plant": {"servo": {"speed_bandwidth": 9.0}, "sensor": {"lag": 0.03}},
     "meta": {...}}                   # optional, free-form: who wrote it, from what

``plant`` holds any subset of the tables of :data:`jaxslide.ranges.PLANT` (robot, servo,
contact, sensor, geometry) and of their fields; what it leaves out keeps the value of the
plant it is applied to (:func:`apply_plant`), so a sensor fit and a plant fit compose:
``--plant plant.json --plant sensor.json`` applies both, in that order. Every field is checked
against its range in :data:`jaxslide.ranges.PLANT` and the sensor's bypass fractions must sum
below 1, before any work; errors name the file, the table, the field, the value and the range.

In a run or tune config the same tables sit under ``[plant]``, with ``file`` naming a plant
file (relative to the config's folder) applied first::

    [plant]
    file = "runs/calibrated/plant.json"
    [plant.sensor]
    force_noise = 1.0
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from jaxslide.model.params import PlantParams
from jaxslide.ranges import PLANT
from jaxslide.validate import ConfigError, check_number, check_unknown

#: The ``format`` entry of a plant file.
FORMAT = "jaxslide-plant"
#: The format's version this code writes and reads.
VERSION = 1


def check_plant_values(plant: PlantParams, section: str = "plant") -> PlantParams:
    """Every field of ``plant`` within :data:`jaxslide.ranges.PLANT`, and the sensor's
    bypass fractions α_0 + α_side + α_stiff < 1 (the sensor must see part of every force).
    Returns ``plant``."""
    for table, ranges in PLANT.items():
        part = getattr(plant, table)
        for name, allowed in ranges.items():
            check_number(f"{section}.{table}", name, float(getattr(part, name)), *allowed)
    s = plant.sensor
    worst = float(s.bypass_base) + float(s.bypass_side) + float(s.bypass_stiffening)
    if worst >= 1.0:
        raise ConfigError(f"{section}.sensor: bypass_base + bypass_side + bypass_stiffening = "
                          f"{worst:g} must stay below 1 (the sensor must see part of every "
                          f"force)")
    return plant


def apply_plant(table: dict[str, Any], base: PlantParams = PlantParams(),
                section: str = "plant") -> PlantParams:
    """``base`` with the fields of ``table`` ({table: {field: number}}, any subset of
    :data:`jaxslide.ranges.PLANT`) set; unknown tables or fields, non-numbers and values out
    of range raise :class:`ConfigError` naming ``section.table.field``."""
    if not isinstance(table, dict):
        raise ConfigError(f"{section}: expected a table of {sorted(PLANT)}, got {table!r}")
    check_unknown(section, table, PLANT)
    parts = {}
    for name, values in table.items():
        if not isinstance(values, dict):
            raise ConfigError(f"{section}.{name}: expected a table of fields, got {values!r}")
        ranges = PLANT[name]
        check_unknown(f"{section}.{name}", values, ranges)
        checked = {k: float(check_number(f"{section}.{name}", k, v, *ranges[k]))
                   for k, v in values.items()}
        parts[name] = dataclasses.replace(getattr(base, name), **checked)
    return check_plant_values(dataclasses.replace(base, **parts), section)


def plant_to_dict(plant: PlantParams, tables=None) -> dict[str, dict[str, float]]:
    """{table: {field: float}} of ``plant`` for ``tables`` (default: all of PLANT)."""
    return {t: {k: float(getattr(getattr(plant, t), k)) for k in PLANT[t]}
            for t in (PLANT if tables is None else tables)}


def write_plant(path, plant: PlantParams | dict, meta: dict | None = None,
                tables=None) -> Path:
    """Write ``plant`` (a PlantParams, of which ``tables`` are written — default all — or a
    {table: {field: value}} dict, written as given) as a plant file; returns the path. The
    values are checked first: a file this writes, :func:`read_plant` reads."""
    if isinstance(plant, PlantParams):
        body = plant_to_dict(plant, tables)
    else:
        body = {t: {k: float(v) for k, v in fields.items()} for t, fields in plant.items()}
    apply_plant(body, section=str(path))
    doc = {"format": FORMAT, "version": VERSION, "plant": body}
    if meta:
        doc["meta"] = meta
    path = Path(path)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def read_plant_table(path) -> dict[str, dict[str, float]]:
    """The ``plant`` table of the plant file ``path``, checked (format, version, fields)."""
    from jaxslide.config.read import read_json_object

    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"plant file not found: {path}")
    doc = read_json_object(path, "plant file")
    if doc.get("format") != FORMAT:
        raise ConfigError(f"{path}: not a plant file (format = {doc.get('format')!r}, "
                          f"expected {FORMAT!r}; written by jaxslide calibrate or "
                          f"jaxslide.model.plant_file.write_plant)")
    if doc.get("version") != VERSION:
        raise ConfigError(f"{path}: plant file version {doc.get('version')!r}; this jaxslide "
                          f"reads version {VERSION}")
    check_unknown(str(path), doc, ("format", "version", "plant", "meta"))
    if "plant" not in doc:
        raise ConfigError(f"{path}: no 'plant' table")
    apply_plant(doc["plant"], section=f"{path}: plant")
    return doc["plant"]


def read_plant(path, base: PlantParams = PlantParams()) -> PlantParams:
    """``base`` with the plant file ``path`` applied."""
    return apply_plant(read_plant_table(path), base, section=f"{path}: plant")


def read_plants(paths, base: PlantParams = PlantParams()) -> PlantParams:
    """``base`` with each plant file of ``paths`` applied in turn (later files win)."""
    for p in paths:
        base = read_plant(p, base)
    return base


def plant_from_config(table: dict[str, Any], base_dir: str | Path = ".",
                      base: PlantParams = PlantParams()) -> PlantParams:
    """A config's ``[plant]`` table: ``file`` (a plant file, relative to ``base_dir``) applied
    to ``base`` first, then the table's own sub-tables."""
    table = dict(table)
    file = table.pop("file", None)
    if file is not None:
        if not isinstance(file, str) or not file:
            raise ConfigError(f"plant.file: expected a plant file's path, got {file!r}")
        path = Path(file) if Path(file).is_absolute() else Path(base_dir) / file
        base = read_plant(path, base)
    return apply_plant(table, base) if table else base
