"""The structured log: records round-trip, the flush budget on disk, a SIGKILLed writer loses at
most the last FLUSH_INTERVAL, truncated lines, the supervisor's appended record, the plot."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from jaxslide_runtime.log import (
    FLUSH_INTERVAL,
    FLUSH_RECORDS,
    LogWriter,
    append_record,
    plot_log,
    read_log,
)

PERIOD = 0.005
#: Slack on the kill test's time bound [s]: the child's scheduling on a shared 2-core machine.
KILL_SLACK = 0.3
DEPLOY = os.path.join(os.path.dirname(__file__), "..", "..", "deploy")


def cycle_record(k, t):
    return {"t": t, "k": k, "state": "ACTIVE", "mode": "control",
            "wrench": np.arange(6.0) + k, "nominal": [0.5, 0.0], "age": 0.001,
            "estimate": np.zeros(3), "force": 20.0 + k, "angle": 0.1, "active": True,
            "command": [0.4, 0.01], "late": 1e-5, "duration": 2e-4, "overruns": 0,
            "faults": []}


def lines_on_disk(path):
    with open(path, encoding="utf-8") as f:
        return f.read().count("\n")


def test_records_round_trip(tmp_path):
    path = tmp_path / "run.jsonl"
    log = LogWriter(path)
    log.header(bundle_sha256="ab" * 32, gains={"force_limit": 45.0})
    log.cycle(cycle_record(0, 0.0))
    nan_record = cycle_record(1, PERIOD)
    nan_record["wrench"] = np.array([math.nan, math.inf, -math.inf, 1.0, 2.0, 3.0])
    log.cycle(nan_record)
    log.event("fault", t=PERIOD, k=1, fault="loop.WATCHDOG", reaction="controlled stop")
    log.close()
    contents = read_log(path)
    assert contents.header["bundle_sha256"] == "ab" * 32 and contents.skipped == 0
    assert [c["k"] for c in contents.cycles] == [0, 1]
    assert contents.cycles[0]["wrench"] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    w = contents.cycles[1]["wrench"]
    assert math.isnan(w[0]) and w[1] == math.inf and w[2] == -math.inf
    assert contents.events[0]["fault"] == "loop.WATCHDOG"
    assert [r["type"] for r in contents.records] == ["header", "cycle", "cycle", "event"]


def test_flush_budget_on_disk(tmp_path):
    """After each record, everything older than FLUSH_INTERVAL is on disk; events at once."""
    path = tmp_path / "run.jsonl"
    log = LogWriter(path, flush_interval=FLUSH_INTERVAL, flush_records=10**9)
    log.header()
    for k in range(400):
        t = k * PERIOD
        log.cycle(cycle_record(k, t))
        must_be_there = 1 + sum(1 for j in range(k + 1) if j * PERIOD <= t - FLUSH_INTERVAL)
        assert lines_on_disk(path) >= must_be_there
    before = lines_on_disk(path)
    log.event("fault", t=2.0, k=400, fault="loop.ESTOP")
    assert lines_on_disk(path) == log.records > before
    log.close()


def test_flush_record_budget_without_time(tmp_path):
    """A clock that does not move (a stalled harness) still flushes every FLUSH_RECORDS."""
    path = tmp_path / "run.jsonl"
    log = LogWriter(path)
    for k in range(3 * FLUSH_RECORDS):
        log.cycle(cycle_record(k, 0.0))
        assert lines_on_disk(path) >= (k + 1) - (FLUSH_RECORDS - 1)
    log.close()


def test_truncated_last_line_is_skipped_and_counted(tmp_path):
    path = tmp_path / "run.jsonl"
    log = LogWriter(path)
    log.header()
    for k in range(5):
        log.cycle(cycle_record(k, k * PERIOD))
    log.close()
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps({"type": "cycle", "t": 5 * PERIOD, "k": 5, "faults": []})[:31])
    contents = read_log(path)
    assert contents.skipped == 1 and [c["k"] for c in contents.cycles] == list(range(5))
    # The supervisor appends after the cut: its record stands on its own line.
    append_record(path, {"type": "event", "event": "supervisor", "reason": "killed by SIGKILL"})
    contents = read_log(path)
    assert contents.skipped == 1 and contents.events[-1]["reason"] == "killed by SIGKILL"
    assert len(contents.cycles) == 5


def test_a_corrupted_middle_line_is_an_error(tmp_path):
    path = tmp_path / "run.jsonl"
    path.write_text('{"type":"header"}\n{"type":"cyc\n{"type":"cycle","k":1}\n')
    with pytest.raises(ValueError, match="line 2"):
        read_log(path)


def test_sigkill_loses_at_most_the_flush_interval(tmp_path):
    path = tmp_path / "run.jsonl"
    script = textwrap.dedent(f"""
        import time, numpy as np
        from jaxslide_runtime.log import LogWriter
        log = LogWriter({str(path)!r})
        log.header()
        t0 = time.monotonic()
        k = 0
        while True:
            deadline = t0 + k * {PERIOD}
            while time.monotonic() < deadline:
                time.sleep(0.0005)
            log.cycle({{"t": time.monotonic(), "k": k, "wrench": np.arange(6.0).tolist(),
                       "command": [0.1, 0.0], "faults": []}})
            k += 1
    """)
    env = dict(os.environ, PYTHONPATH=os.path.abspath(DEPLOY))
    child = subprocess.Popen([sys.executable, "-c", script], env=env)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            if path.exists() and lines_on_disk(path) > 300:  # ~1.5 s of cycles
                break
            time.sleep(0.05)
        t_kill = time.monotonic()
        os.kill(child.pid, signal.SIGKILL)
    finally:
        child.wait(timeout=10)
    assert child.returncode == -signal.SIGKILL
    contents = read_log(path)
    ks = [c["k"] for c in contents.cycles]
    assert ks == list(range(len(ks))) and len(ks) > 300
    assert contents.skipped in (0, 1)
    assert contents.cycles[-1]["t"] >= t_kill - FLUSH_INTERVAL - KILL_SLACK


def test_plot_log_writes_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    path = tmp_path / "run.jsonl"
    log = LogWriter(path)
    log.header(gains={"force_limit": 45.0, "activation_force": 15.0})
    for k in range(200):
        record = cycle_record(k, k * PERIOD)
        record["state"] = "ACTIVE" if k < 150 else "ERROR"
        record["faults"] = ["loop.WATCHDOG"] if k == 150 else []
        log.cycle(record)
    log.event("fault", t=0.75, k=150, fault="loop.WATCHDOG", reaction="controlled stop")
    log.close()
    out = tmp_path / "run.png"
    assert plot_log(path, out) == str(out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_plot_log_without_matplotlib_says_how_to_install(tmp_path, monkeypatch):
    path = tmp_path / "run.jsonl"
    LogWriter(path).close()
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(ImportError, match=r"jaxslide-runtime\[plot\]"):
        plot_log(path, tmp_path / "x.png")
