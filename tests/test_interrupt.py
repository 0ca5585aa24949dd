"""Ctrl-C during `jaxslide tune`: one line, a prompt exit, the last checkpoint intact, and
--resume goes on from it (the program as a user runs it: a subprocess, a real SIGINT)."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from jaxslide.interrupt import INTERRUPTED

#: The longest a run may take to exit after SIGINT [s] (the waiting thread exits at once; the
#: rest is the process's own teardown on a loaded 2-core machine).
EXIT_WITHIN_S = 2.0
#: How long to wait for the first checkpoint of the small run below [s].
CHECKPOINT_WAIT_S = 300.0

CONFIG = """
[scenarios]
count = 4
[simulation]
horizon = 0.5
[tune]
steps = 6
eval_count = 4
eval_every = 1
checkpoint_every = 1
"""


def _start(config, out, *extra):
    return subprocess.Popen([sys.executable, "-m", "jaxslide", "tune", "--config", str(config),
                             "--out", str(out), "--no-progress", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "JAX_PLATFORMS": "cpu"})


def _interrupt(process):
    sent = time.monotonic()
    process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=60)
    return time.monotonic() - sent, out, err


@pytest.fixture
def config(tmp_path):
    path = tmp_path / "tune.toml"
    path.write_text(CONFIG)
    return path


def test_ctrl_c_during_compilation_exits_at_once_with_one_line(config, tmp_path):
    process = _start(config, tmp_path / "run")
    time.sleep(3.0)  # importing and compiling: no step has finished
    assert process.poll() is None
    seconds, _, err = _interrupt(process)
    assert process.returncode == INTERRUPTED
    assert seconds < EXIT_WITHIN_S
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxslide: interrupted"), err
    assert "Traceback" not in err


@pytest.mark.slow
def test_ctrl_c_keeps_the_last_checkpoint_and_resume_finishes(config, tmp_path):
    out = tmp_path / "run"
    checkpoint = out / "checkpoint.npz"
    process = _start(config, out)
    start = time.monotonic()
    while not checkpoint.is_file():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() - start < CHECKPOINT_WAIT_S
        time.sleep(0.05)
    seconds, _, err = _interrupt(process)
    assert process.returncode == INTERRUPTED and seconds < EXIT_WITHIN_S
    assert err.strip() == (f"jaxslide: interrupted; the last checkpoint is kept in {checkpoint}"
                           " (continue with --resume)")
    with np.load(checkpoint, allow_pickle=False) as data:  # complete, readable
        assert "meta" in data.files
    resumed = _start(config, out, "--resume")
    _, err = resumed.communicate(timeout=CHECKPOINT_WAIT_S)
    assert resumed.returncode == 0, err
    assert (out / "gains.json").is_file()
