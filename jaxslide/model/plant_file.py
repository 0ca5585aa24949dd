"""Plant files: a :class:`~jaxslide.model.params.PlantParams` as JSON, whole or in part.

A calibration writes what it identified (``jaxslide calibrate plant`` a ``plant.json``, the
sensor fit a ``sensor.json``) and every command reads it back with ``--plant FILE`` (or a
config's ``[plant]`` table, below). The format is plain JSON, no pickle::

    {"format": "jaxslide-plant", "version": 1,
     "plant": {"servo": {"speed_bandwidth": 9.0}, "sensor": {"lag": 0.03}},
     "meta": {...}}                   # optional, free-form: who wrote it, from what

``plant`` holds any subset of the tables of :data:`jaxslide.ranges.PLANT` (robot, servo,
contact, sensor, geometry, pedestrian) and of their fields, and optionally ``loop``
(:data:`jaxslide.ranges.LOOP`: ``latency_steps``, the real loop's command latency, which
sets ``SimConfig.latency_steps``); what it leaves out keeps the value of the plant it is
applied to (:func:`apply_plant`, :func:`apply_loop`), so a sensor fit and a plant fit compose:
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
from jaxslide.ranges import LOOP, PLANT
from jaxslide.validate import ConfigError, check_number, check_unknown

#: The ``format`` entry of a plant file.
FORMAT = "jaxslide-plant"
#: The format's version this code writes and reads.
VERSION = 1
#: The table of a plant file that sets the simulation's loop, not PlantParams.
LOOP_TABLE = "loop"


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
    check_unknown(section, table, (*PLANT, LOOP_TABLE))
    loop_values(table, section)  # checked here too, applied by apply_loop
    parts = {}
    for name, values in table.items():
        if name == LOOP_TABLE:
            continue
        if not isinstance(values, dict):
            raise ConfigError(f"{section}.{name}: expected a table of fields, got {values!r}")
        ranges = PLANT[name]
        check_unknown(f"{section}.{name}", values, ranges)
        checked = {k: float(check_number(f"{section}.{name}", k, v, *ranges[k]))
                   for k, v in values.items()}
        parts[name] = dataclasses.replace(getattr(base, name), **checked)
    return check_plant_values(dataclasses.replace(base, **parts), section)


def loop_values(table: dict[str, Any], section: str = "plant") -> dict[str, int]:
    """The checked ``loop`` table of a plant table ({} where absent)."""
    loop = table.get(LOOP_TABLE, {})
    if not isinstance(loop, dict):
        raise ConfigError(f"{section}.{LOOP_TABLE}: expected a table of fields, got {loop!r}")
    check_unknown(f"{section}.{LOOP_TABLE}", loop, LOOP)
    return {k: check_number(f"{section}.{LOOP_TABLE}", k, v, *LOOP[k]) for k, v in loop.items()}


def apply_loop(table: dict[str, Any], sim, section: str = "plant"):
    """``sim`` (a SimConfig) with the plant table's ``loop`` fields set."""
    values = loop_values(table, section)
    return dataclasses.replace(sim, **values) if values else sim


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
        body = {t: {k: (int(v) if t == LOOP_TABLE else float(v)) for k, v in fields.items()}
                for t, fields in plant.items()}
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


def read_plants(paths, base: PlantParams = PlantParams(), sim=None):
    """``base`` with each plant file of ``paths`` applied in turn (later files win); with
    ``sim`` (a SimConfig), (plant, sim) with the files' ``loop`` fields applied to it too."""
    for p in paths:
        table = read_plant_table(p)
        base = apply_plant(table, base, section=f"{p}: plant")
        if sim is not None:
            sim = apply_loop(table, sim, section=f"{p}: plant")
    return base if sim is None else (base, sim)


def plant_from_config(table: dict[str, Any], base_dir: str | Path = ".",
                      base: PlantParams = PlantParams()) -> tuple[PlantParams, dict]:
    """A config's ``[plant]`` table: ``file`` (a plant file, relative to ``base_dir``) applied
    to ``base`` first, then the table's own sub-tables. Returns (plant, loop): loop the
    ``loop`` fields of the file and the table (the table's win), for the SimConfig."""
    table = dict(table)
    file = table.pop("file", None)
    loop: dict = {}
    if file is not None:
        if not isinstance(file, str) or not file:
            raise ConfigError(f"plant.file: expected a plant file's path, got {file!r}")
        path = Path(file) if Path(file).is_absolute() else Path(base_dir) / file
        file_table = read_plant_table(path)
        base = apply_plant(file_table, base, section=f"{path}: plant")
        loop.update(loop_values(file_table, f"{path}: plant"))
    if table:
        base = apply_plant(table, base)
        loop.update(loop_values(table))
    return base, loop
