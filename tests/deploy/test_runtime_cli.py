"""`jaxslide-runtime`: flag validation, `check`, `plot`, `run` in process with fakes, and the
supervised `run` as a real process tree: SIGTERM (exit 143, one stderr line, outputs zeroed by
the loop) and SIGKILL of the loop process (the supervisor zeroes, disables and logs)."""

from __future__ import annotations

import collections
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

sys.path.insert(0, os.path.dirname(__file__))

import test_loop  # noqa: E402  (the Protocol-level fakes)
from jaxslide_runtime import cli  # noqa: E402
from jaxslide_runtime.clock import SteppedClock  # noqa: E402
from jaxslide_runtime.log import FLUSH_INTERVAL, LogWriter, read_log  # noqa: E402
from test_loop import (PERIOD, QOLO_LIMITS, FakeNominal, FakeRuntime, FakeSensor,  # noqa: E402
                       FakeWheels, fake_bundle)

TESTS = os.path.dirname(os.path.abspath(__file__))
DEPLOY = os.path.abspath(os.path.join(TESTS, "..", "..", "deploy"))
#: How long the process tests wait for the loop to reach a state [s] (1 s calibration + start).
WAIT = 30.0
#: Tries of a supervised run whose loop a loaded test machine stalled (run_supervised).
STALL_TRIES = 3
#: Slack on the kill test's time bound [s] (scheduling on a shared 2-core machine).
KILL_SLACK = 0.3
#: The supervised runs' nominal speed [m/s], and the ACTIVE cycles the process tests wait
#: for: the ramp from rest to it at Qolo's acceleration limit (0.3 / (2 m/s² · 5 ms) = 30
#: periods) and 10 more, so the loop is moving at that speed when it is signalled.
NOMINAL_SPEED = 0.3
MOVING_CYCLES = math.ceil(NOMINAL_SPEED / (QOLO_LIMITS.max_acceleration * PERIOD)) + 10


def run_main(argv, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as exit_:
        code = exit_.code
    out = capsys.readouterr()
    return code, out.out, out.err


def base_run_args(tmp_path, **override):
    args = {"--bundle": "paper", "--sensor": "loop://", "--wheels": "record",
            "--nominal": "constant:0.3,0", "--log": str(tmp_path / "run.jsonl")}
    args.update(override)
    return ["run"] + [x for kv in args.items() for x in kv]


# ---------------------------------------------------------------------------------------------
# Validation: every flag, before any work
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("flag, value, expected", [
    ("--bundle", "missing.bundle", "no such file"),
    ("--sensor", "nope://x", "no 'nope' URL handler"),
    ("--sensor", "/dev/does-not-exist", "no such serial device"),
    ("--wheels", "spidev:0", "BUS.DEVICE"),
    ("--wheels", "i2c:1", "allowed: spidev"),
    ("--wheels", "socket:/no/such/folder/x", "existing folder"),
    ("--nominal", "constant:2.0,0", "outside Qolo's [-0.7, 1.5] m/s"),
    ("--nominal", "constant:0,5", "outside Qolo's ±1.1783 rad/s"),
    ("--nominal", "constant:a,0", "'a' is not a number"),
    ("--nominal", "constant:nan,0", "must be finite"),
    ("--nominal", "linear-ds:1", "X,Y"),
    ("--nominal", "linear-ds:1,2,0", "SPEED = 0 m/s"),
    ("--nominal", "udp:host:99999", "PORT in 1–65535"),
    ("--nominal", "joystick", "allowed: constant:V,W"),
    ("--clock", "realtime", "allowed: monotonic, lockstep:PATH"),
    ("--clock", "lockstep:/no/such.sock", "not a listening UNIX socket"),
    ("--log", "/no/such/folder/run.jsonl", "does not exist"),
    ("--duration", "-1", "must be > 0"),
    ("--duration", "inf", "must be finite"),
    ("--baudrate", "fast", "not an integer"),
    ("--baudrate", "10", "outside 1200–4000000"),
])
def test_bad_flags_are_refused_with_flag_value_and_allowed(tmp_path, capsys, monkeypatch, flag,
                                                           value, expected):
    opened = []
    monkeypatch.setattr(cli, "make_wheels", lambda spec: opened.append(spec))
    argv = base_run_args(tmp_path)
    if flag in argv:
        argv[argv.index(flag) + 1] = value
    else:
        argv += [flag, value]
    code, _, err = run_main(argv, capsys)
    assert code == 2
    assert f"argument {flag}" in err and value in err and expected in err
    assert opened == [] and not (tmp_path / "run.jsonl").exists()


def test_version(capsys):
    code, out, _ = run_main(["--version"], capsys)
    assert code == 0 and out.startswith("jaxslide-runtime ")


# ---------------------------------------------------------------------------------------------
# check, plot
# ---------------------------------------------------------------------------------------------

def test_check_prints_gains_estimator_hash_provenance(capsys, monkeypatch):
    monkeypatch.setattr(cli, "load_bundle_arg", lambda value: fake_bundle())
    code, out, _ = run_main(["check", "paper"], capsys)
    assert code == 0
    assert "5e" * 32 in out and "estimator   raw" in out
    assert "force_limit" in out and "45 N" in out and "(range 10–65)" in out
    assert '"seed": 7' in out


def test_check_refused_bundle_exits_1_with_the_loaders_message(tmp_path, capsys, monkeypatch):
    bad = tmp_path / "bad.bundle"
    bad.write_bytes(b"junk")

    def refuse(value):
        raise ValueError("schema_version: 2 is not supported (this runtime reads 1)")

    monkeypatch.setattr(cli, "load_bundle_arg", refuse)
    code, _, err = run_main(["check", str(bad)], capsys)
    assert code == 1 and "refused: schema_version: 2 is not supported" in err


def test_plot_command(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    log = LogWriter(tmp_path / "run.jsonl")
    log.header(gains={"force_limit": 45.0, "activation_force": 15.0})
    for k in range(50):
        log.cycle({"t": k * 0.005, "k": k, "state": "ACTIVE", "force": 20.0, "angle": 0.1,
                   "command": [0.3, 0.0], "nominal": [0.3, 0.0], "faults": []})
    log.close()
    code, out, _ = run_main(["plot", str(tmp_path / "run.jsonl")], capsys)
    assert code == 0 and out.strip() == str(tmp_path / "run.png")
    assert (tmp_path / "run.png").read_bytes()[:4] == b"\x89PNG"


# ---------------------------------------------------------------------------------------------
# run in this process (--no-supervisor) with fakes and a stepped clock
# ---------------------------------------------------------------------------------------------

@pytest.fixture
def fakes(monkeypatch):
    made = {}

    def wheels(spec):
        made["wheels"] = FakeWheels()
        return made["wheels"]

    monkeypatch.setattr(cli, "load_bundle_arg", lambda value: fake_bundle())
    monkeypatch.setattr(cli, "make_runtime", lambda bundle: FakeRuntime(bundle=bundle))
    monkeypatch.setattr(cli, "make_sensor", lambda port, baud: made.setdefault(
        "sensor", FakeSensor()))
    monkeypatch.setattr(cli, "make_wheels", wheels)
    monkeypatch.setattr(cli, "make_nominal", lambda spec: FakeNominal((0.3, 0.0)))
    monkeypatch.setattr(cli, "make_odometry", test_loop.Odometry)
    monkeypatch.setattr(cli, "make_clock", lambda spec: SteppedClock())
    return made


def test_run_in_process_activates_controls_and_ends_clean(tmp_path, capsys, fakes):
    argv = base_run_args(tmp_path) + ["--duration", "1.5", "--activate", "--no-supervisor"]
    code, _, err = run_main(argv, capsys)
    assert code == 0, err
    contents = read_log(tmp_path / "run.jsonl")
    assert contents.header["bundle_sha256"] == "5e" * 32
    assert contents.header["gains"]["force_limit"] == 45.0
    assert any(c["state"] == "ACTIVE" and c["command"][0] == pytest.approx(0.3)
               for c in contents.cycles)
    assert contents.events[-1]["to"] == "FINALIZED"
    assert fakes["wheels"].writes[-1] == (0.0, 0.0)
    assert fakes["wheels"].timeline[-1] == ("close",)


def test_run_refuses_a_bad_bundle_before_opening_anything(tmp_path, capsys, fakes, monkeypatch):
    def refuse(value):
        raise ValueError("sha256: does not match the contents")

    monkeypatch.setattr(cli, "load_bundle_arg", refuse)
    code, _, err = run_main(base_run_args(tmp_path) + ["--no-supervisor"], capsys)
    assert code == 1 and "--bundle paper: refused: sha256" in err and "wheels" not in fakes


def test_run_sensor_configuration_failure_exits_4(tmp_path, capsys, fakes):
    fakes["sensor"] = FakeSensor(fail_open=OSError("[Errno 5] Input/output error"))
    code, _, err = run_main(base_run_args(tmp_path) + ["--no-supervisor"], capsys)
    assert code == 4 and "Input/output error" in err
    assert read_log(tmp_path / "run.jsonl").events[-1]["to"] == "FINALIZED"


# ---------------------------------------------------------------------------------------------
# run as a process tree: the supervisor and the loop process
# ---------------------------------------------------------------------------------------------

CHILD = textwrap.dedent("""
    import sys
    sys.path.insert(0, {tests!r})
    import test_loop as fakes
    from jaxslide_runtime import cli
    cli.load_bundle_arg = lambda value: fakes.fake_bundle()
    cli.make_runtime = lambda bundle: fakes.FakeRuntime(bundle=bundle)
    cli.make_sensor = lambda port, baud: fakes.FakeSensor()
    cli.make_wheels = lambda spec: fakes.FileWheels({wheels!r})
    cli.make_nominal = lambda spec: fakes.FakeNominal((0.3, 0.0))
    cli.make_odometry = fakes.Odometry
    sys.exit(cli.main(sys.argv[1:]))
""")


def start_supervised(tmp_path):
    wheels = str(tmp_path / "wheels.txt")
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(tests=TESTS, wheels=wheels))
    env = dict(os.environ, PYTHONPATH=DEPLOY)
    argv = [sys.executable, str(script)] + base_run_args(tmp_path) + ["--activate"]
    proc = subprocess.Popen(argv, env=env, stderr=subprocess.PIPE, text=True)
    return proc, tmp_path / "run.jsonl", wheels


class Stalled(Exception):
    """The loop latched ``loop.LATE``: the test machine stalled it for over 2 periods."""


def stalled(contents) -> bool:
    return any("loop.LATE" in c.get("faults", ()) for c in contents.cycles) or any(
        e.get("fault") == "loop.LATE" for e in contents.events)


def wait_active(proc, log_path, cycles=MOVING_CYCLES):
    deadline = time.monotonic() + WAIT
    contents = None
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        if log_path.exists():
            contents = read_log(log_path)
            if stalled(contents):
                raise Stalled(_log_summary(contents))
            if sum(c["state"] == "ACTIVE" for c in contents.cycles) >= cycles:
                return contents
        time.sleep(0.05)
    raise AssertionError(f"the loop did not become ACTIVE for {cycles} cycles in {WAIT} s: "
                         f"{_log_summary(contents)}")


def run_supervised(tmp_path, act):
    """Start a supervised run, wait until it moves, then ``act(proc)`` (a signal, say) and
    wait for the supervisor to exit. Returns ``(proc, err, contents at ACTIVE, final log,
    wheels file)``. A run whose loop latched ``loop.LATE`` (stopped the robot, correctly,
    because a loaded test machine stalled it for over 2 periods: not what these tests check)
    is tried again in a fresh folder, at most :data:`STALL_TRIES` times in all."""
    for attempt in range(1, STALL_TRIES + 1):
        folder = tmp_path / f"try{attempt}"
        folder.mkdir()
        proc, log_path, wheels = start_supervised(folder)
        try:
            contents = wait_active(proc, log_path)
            act(proc, contents)
            _, err = proc.communicate(timeout=WAIT)
            final = read_log(log_path)
            if stalled(final):
                raise Stalled(_log_summary(final))
            return proc, err, contents, final, wheels
        except Stalled as e:
            if attempt == STALL_TRIES:
                raise AssertionError(f"the loop latched loop.LATE in all {STALL_TRIES} tries "
                                     f"(the test machine stalls it): {e}") from None
        finally:
            proc.kill()


def _log_summary(contents) -> str:
    """The states the log went through, its faults and its last events, for a failure's
    message (a loop that latched ERROR, say after a stall of the test machine, says so)."""
    if contents is None:
        return "no log was written"
    states = collections.Counter(c["state"] for c in contents.cycles)
    faults = collections.Counter(f for c in contents.cycles for f in c.get("faults", ()))
    events = [{k: v for k, v in e.items() if k != "type"} for e in contents.events[-4:]]
    return f"cycles by state {dict(states)}, faults {dict(faults)}, last events {events}"


def wheel_lines(path):
    with open(path, encoding="utf-8") as f:
        return [line.split() for line in f]


def test_sigterm_zeroes_flushes_and_exits_143(tmp_path):
    # to the supervisor, which forwards it
    proc, err, contents, final, wheels = run_supervised(
        tmp_path, lambda proc, contents: proc.send_signal(signal.SIGTERM))
    assert proc.returncode == 128 + signal.SIGTERM
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "SIGTERM: zero command, outputs disabled" in lines[0]
    assert final.skipped == 0
    assert [e["event"] for e in final.events[-3:]] == ["fault", "shutdown", "transition"]
    assert final.events[-3]["fault"] == "loop.SIGNAL" and final.events[-1]["to"] == "FINALIZED"
    loop_pid = str(contents.header["pid"])
    assert loop_pid != str(proc.pid)
    ours = [line[1:] for line in wheel_lines(wheels) if line[0] == loop_pid]
    assert ["write", "0.3", "0.0"] in ours
    assert ours[-2:] == [["write", "0.0", "0.0"], ["disable"]]
    assert not any(e["event"] == "supervisor" for e in final.events)


def test_sigkill_of_the_loop_process_supervisor_zeroes_disables_and_logs(tmp_path):
    kill_times = []

    def kill_the_loop(proc, contents):
        kill_times.append(time.monotonic())
        os.kill(contents.header["pid"], signal.SIGKILL)

    proc, err, contents, final, wheels = run_supervised(tmp_path, kill_the_loop)
    loop_pid = contents.header["pid"]
    assert loop_pid != proc.pid and contents.header["supervisor_pid"] == proc.pid
    t_kill = kill_times[-1]
    assert proc.returncode == 128 + signal.SIGKILL
    assert "killed by SIGKILL" in err and "zeroed and disabled" in err
    assert final.skipped in (0, 1)
    assert final.records[-1]["event"] == "supervisor"
    assert final.records[-1]["reason"] == "killed by SIGKILL"
    # Nothing logged before the kill is lost beyond the flush budget (same monotonic clock).
    ks = [c["k"] for c in final.cycles]
    assert ks == list(range(len(ks)))
    assert final.cycles[-1]["t"] >= t_kill - FLUSH_INTERVAL - KILL_SLACK
    # The loop was moving when killed; then the supervisor wrote zero and disabled.
    lines = wheel_lines(wheels)
    last_loop = max(i for i, line in enumerate(lines) if line[0] == str(loop_pid))
    assert lines[last_loop][1:] == ["write", "0.3", "0.0"]
    supervisor = [line[1:] for line in lines[last_loop + 1:]]
    assert supervisor[:2] == [["write", "0.0", "0.0"], ["disable"]]
    assert all(line[0] == str(proc.pid) for line in lines[last_loop + 1:])


def test_python_dash_m_entry_point(tmp_path):
    env = dict(os.environ, PYTHONPATH=DEPLOY)
    done = subprocess.run([sys.executable, "-m", "jaxslide_runtime", "run", "--bundle",
                           "paper", "--sensor", "loop://", "--wheels", "bogus", "--nominal",
                           "constant:0,0", "--log", str(tmp_path / "x.jsonl")],
                          check=False, env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "argument --wheels: 'bogus'" in done.stderr
