"""``pip install ./deploy`` into a fresh virtual environment without JAX, then its command
(issue 12 §1): the runtime installs with NumPy and pyserial only, and nothing it imports pulls
in JAX, Flax, optax or jaxslide."""

from __future__ import annotations

import json
import subprocess
import venv
from pathlib import Path

import pytest

# The module-scoped fixtures are built once per worker: this file's tests stay on one xdist
# worker so that they are built once (make test runs --dist loadgroup).
pytestmark = pytest.mark.xdist_group("test_install")

ROOT = Path(__file__).resolve().parents[2]
#: Packages the robot's computer must not need.
FORBIDDEN = ("jax", "jaxlib", "flax", "optax", "jaxslide", "scipy", "tensorflow")
#: Every module of the runtime, imported together in the fresh environment.
MODULES = ["jaxslide_runtime", "jaxslide_runtime.qolo", "jaxslide_runtime.interfaces",
           "jaxslide_runtime.sliding_ds", "jaxslide_runtime.lstm", "jaxslide_runtime.bundle",
           "jaxslide_runtime.runtime", "jaxslide_runtime.drivers.rokubi",
           "jaxslide_runtime.drivers.qolo_wheels", "jaxslide_runtime.nominal",
           "jaxslide_runtime.clock", "jaxslide_runtime.log", "jaxslide_runtime.loop",
           "jaxslide_runtime.cli"]


@pytest.fixture(scope="module")
def fresh_venv(tmp_path_factory):
    where = tmp_path_factory.mktemp("robot") / "venv"
    venv.EnvBuilder(with_pip=True).create(where)
    python = where / "bin" / "python"
    done = subprocess.run([str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                           str(ROOT / "deploy")], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return where


def test_installs_with_numpy_and_pyserial_only(fresh_venv):
    python = fresh_venv / "bin" / "python"
    listing = subprocess.run([str(python), "-m", "pip", "list", "--format=json"],
                             capture_output=True, text=True, check=True)
    installed = {p["name"].lower() for p in json.loads(listing.stdout)}
    assert {"jaxslide-runtime", "numpy", "pyserial"} <= installed
    assert not installed & set(FORBIDDEN), installed & set(FORBIDDEN)
    code = (f"import importlib, sys, json; mods = {MODULES!r}\n"
            "for m in mods: importlib.import_module(m)\n"
            f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})))")
    # Run outside the checkout, so the installed copy (not deploy/) is what is imported.
    done = subprocess.run([str(python), "-c", code], capture_output=True, text=True,
                          cwd=fresh_venv, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout) == []


def test_its_command_runs(fresh_venv, tmp_path):
    exe = fresh_venv / "bin" / "jaxslide-runtime"
    version = subprocess.run([str(exe), "--version"], capture_output=True, text=True, timeout=60)
    assert version.returncode == 0 and "0.1.0" in version.stdout + version.stderr
    check = subprocess.run([str(exe), "check", "paper"], capture_output=True, text=True,
                           timeout=60, cwd=tmp_path)
    assert check.returncode == 0, check.stderr
    assert "force_limit" in check.stdout
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really a bundle")
    refused = subprocess.run([str(exe), "check", str(bad)], capture_output=True, text=True,
                             timeout=60)
    assert refused.returncode == 1 and "not a readable bundle" in refused.stderr
