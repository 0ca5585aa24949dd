"""The jaxslide program's process-wide settings (jaxslide/startup.py): every CPU core as a device
by default, the persistent compilation cache on by default, both movable and off; and the
results of a run split over CPU devices equal to one device's."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxslide import cli, startup

ROOT = Path(__file__).resolve().parents[1]
#: Per-scenario metrics of a run split over 3 CPU devices against one device: equal up to
#: float32 rounding, which depends on the sub-batch size (relative, against each metric's
#: largest magnitude over the batch).
SPLIT_RTOL = 1e-4

TINY = """
[scenarios]
count = 5
[simulation]
horizon = 0.4
"""


def run_cli(tmp_path, name, *flags, env=None):
    """``python -m jaxslide [flags] simulate`` on a 5-scenario config; returns config.json and
    the per-scenario metrics of the run."""
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / name
    full_env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "deploy")]),
                **(env or {})}
    full_env = {k: v for k, v in full_env.items() if v is not None}
    proc = subprocess.run([sys.executable, "-m", "jaxslide", *flags, "simulate", "--config",
                           str(config), "--out", str(out)], env=full_env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    record = json.loads((out / "config.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())["per_scenario"]
    return record, metrics


def entries(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.is_file()] if folder.exists() else []


def test_parse_cpu_devices():
    assert startup.parse_cpu_devices("auto") == startup.host_cores()
    assert startup.parse_cpu_devices(" AUTO ") == startup.host_cores()
    assert startup.parse_cpu_devices("3") == 3
    assert startup.parse_cpu_devices(1) == 1
    for bad in ("0", "-2", "x", "2.5", str(startup.MAX_CPU_DEVICES + 1)):
        with pytest.raises(ValueError, match=rf"JAXSLIDE_CPU_DEVICES = '{bad}'.*'auto'"):
            startup.parse_cpu_devices(bad, "JAXSLIDE_CPU_DEVICES")


def test_the_cli_imports_start_no_jax_backend():
    """The CPU device count can be set only before JAX's backends start; the command line sets
    it after reading its flags, so nothing it imports may run a JAX operation on import."""
    code = ("from jax._src import xla_bridge as xb\n"
            "import jaxslide.__main__, jaxslide.cli, jaxslide.tune.tuner, jaxslide.tune.optimizers\n"
            "import jaxslide.experiments.paper_speeds, jaxslide.experiments.paper_crowd\n"
            "import jaxslide.tune.sensitivity, jaxslide.identify.plant, jaxslide.render\n"
            "import jaxslide.hil, jaxslide.export\n"
            "print(xb.backends_are_initialized())\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "deploy")])}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "False"


def test_default_every_core_and_the_cache_in_the_user_cache_folder(tmp_path):
    xdg = tmp_path / "xdg"
    record, _ = run_cli(tmp_path, "default", env={"XDG_CACHE_HOME": str(xdg),
                                                   "JAX_COMPILATION_CACHE_DIR": None,
                                                   "JAXSLIDE_CPU_DEVICES": None,
                                                   "JAXSLIDE_COMPILE_CACHE": None})
    assert record["devices"]["platform"] == "cpu"
    assert record["devices"]["device_count"] == startup.host_cores()
    assert entries(xdg / "jaxslide" / "xla"), "no compiled program was stored"


def test_flags_override_the_environment_and_a_split_run_equals_one_device(tmp_path):
    cache = tmp_path / "env-cache"
    one, m1 = run_cli(tmp_path, "one", env={"JAXSLIDE_CPU_DEVICES": "1",
                                            "JAXSLIDE_COMPILE_CACHE": str(cache)})
    assert one["devices"]["device_count"] == 1
    assert entries(cache)
    xdg = tmp_path / "xdg-off"
    three, m3 = run_cli(tmp_path, "three", "--cpu-devices", "3", "--compile-cache", "off",
                        env={"JAXSLIDE_CPU_DEVICES": "1", "XDG_CACHE_HOME": str(xdg),
                             "JAX_COMPILATION_CACHE_DIR": None})
    assert three["devices"]["device_count"] == 3
    assert not entries(xdg), "--compile-cache off stored programs"
    for name, values in m1.items():
        a, b = np.asarray(values), np.asarray(m3[name])
        scale = max(float(np.abs(a).max()), 1.0)
        np.testing.assert_allclose(b, a, rtol=0, atol=SPLIT_RTOL * scale, err_msg=name)


def test_bad_values_are_refused_before_any_work(tmp_path, capsys, monkeypatch):
    out = tmp_path / "never"
    assert cli.main(["--cpu-devices", "0", "simulate", "--out", str(out)]) == 2
    assert "--cpu-devices = '0'" in capsys.readouterr().err
    monkeypatch.setenv("JAXSLIDE_CPU_DEVICES", "many")
    assert cli.main(["simulate", "--out", str(out)]) == 2
    assert "JAXSLIDE_CPU_DEVICES = 'many'" in capsys.readouterr().err
    monkeypatch.delenv("JAXSLIDE_CPU_DEVICES")
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["--compile-cache", str(blocker / "sub"), "simulate", "--out", str(out)]) == 2
    assert "compilation cache folder" in capsys.readouterr().err
    assert not out.exists()
