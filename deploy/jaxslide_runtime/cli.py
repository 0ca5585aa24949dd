"""``jaxslide-runtime``: run the 200 Hz loop on Qolo, check a bundle, plot a log.

    jaxslide-runtime run --bundle FILE|paper --sensor PORT_OR_URL [--baudrate N]
                         --wheels spidev:B.D|socket:PATH|record
                         --nominal constant:V,W|linear-ds:X,Y[,SPEED]|udp:HOST:PORT
                         [--clock monotonic|lockstep:PATH] --log FILE [--duration S] [--activate]
    jaxslide-runtime check FILE|paper
    jaxslide-runtime plot LOG [--out PNG]
    jaxslide-runtime --version

Every flag is checked before anything is opened; a bad value exits 2 with a message naming the
flag, the value and what is allowed.

``run`` keeps a small supervisor process: it opens the wheel output, disables it, then forks
the loop process (which opens the sensor, the nominal source, the clock and the log) and waits.
SIGINT, SIGTERM and SIGUSR1 (e-stop) sent to the supervisor are forwarded to the loop. If the
loop process dies abnormally (killed, crashed), the supervisor writes zero, disables the
outputs and appends a ``supervisor`` event to the log. Exit codes: 0 ended cleanly, 1 refused
(bundle, wheel output) or the loop crashed, 2 bad arguments, 3 ended with ERROR latched, 4
a device of the loop could not be opened or the sensor configured, 130 / 143 SIGINT /
SIGTERM, 128 + N the loop was killed by signal N.

The device drivers, the runtime and the bundle loader are imported when a command needs them
(``make_*`` below), so ``check`` and ``plot`` work without serial or SPI support installed.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import signal
import stat
import sys
import traceback
from typing import NamedTuple

from jaxslide_runtime import qolo

PROG = "jaxslide-runtime"
EXIT_REFUSED = 1
EXIT_NOT_STARTED = 4  # = loop.EXIT_NOT_STARTED
#: The baud rates a serial port accepts here (the Rokubi's default is 460800).
BAUDRATE_RANGE = (1200, 4_000_000)


# -------------------------------------------------------------------------------------------------
# Argument types: each returns the validated value or raises ArgumentTypeError saying what is allowed
# -------------------------------------------------------------------------------------------------

def _float(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{what} {text!r} must be finite")
    return value


def bundle_arg(text: str) -> str:
    if text == "paper":
        return text
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"{text!r}: no such file (a bundle written by "
                                         "`jaxslide export`, or 'paper' for the paper's gains)")
    return text


def sensor_arg(text: str) -> str:
    if "://" in text:
        scheme = text.split("://", 1)[0]
        if not scheme.isidentifier() or importlib.util.find_spec(
                f"serial.urlhandler.protocol_{scheme}") is None:
            raise argparse.ArgumentTypeError(
                f"{text!r}: pyserial has no {scheme!r} URL handler (allowed: a serial device "
                "path such as /dev/ttyUSB0, or a pyserial URL such as socket://HOST:PORT, "
                "rfc2217://HOST:PORT, loop://)")
        return text
    if not os.path.exists(text):
        raise argparse.ArgumentTypeError(f"{text!r}: no such serial device (allowed: a device "
                                         "path such as /dev/ttyUSB0, or a pyserial URL)")
    if not stat.S_ISCHR(os.stat(text).st_mode):
        raise argparse.ArgumentTypeError(f"{text!r} is not a character device (a serial port "
                                         "or a pseudo-terminal)")
    return text


def baudrate_arg(text: str) -> int:
    lo, hi = BAUDRATE_RANGE
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer (baud, {lo}–{hi})") from None
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"{value} is outside {lo}–{hi} baud")
    return value


def wheels_arg(text: str) -> str:
    allowed = "allowed: spidev:BUS.DEVICE (e.g. spidev:0.0), socket:PATH, record"
    if text == "record":
        return text
    kind, _, rest = text.partition(":")
    if kind == "spidev":
        bus, dot, device = rest.partition(".")
        if not (dot and bus.isdigit() and device.isdigit()):
            raise argparse.ArgumentTypeError(f"{text!r}: spidev needs BUS.DEVICE, two "
                                             f"non-negative integers ({allowed})")
        return text
    if kind == "socket":
        parent = os.path.dirname(os.path.abspath(rest)) if rest else ""
        if not rest or not os.path.isdir(parent):
            raise argparse.ArgumentTypeError(f"{text!r}: socket needs a PATH in an existing "
                                             f"folder ({allowed})")
        return text
    raise argparse.ArgumentTypeError(f"{text!r} is not a wheel output ({allowed})")


def nominal_arg(text: str) -> str:
    try:
        return _nominal_arg(text)
    except argparse.ArgumentTypeError as error:
        message = str(error)
        if not message.startswith(repr(text)):
            message = f"{text!r}: {message}"
        raise argparse.ArgumentTypeError(message) from None


def _nominal_arg(text: str) -> str:
    allowed = ("allowed: constant:V,W [m/s, rad/s], linear-ds:X,Y[,SPEED] [m, m, m/s], "
               "udp:HOST:PORT")
    kind, _, rest = text.partition(":")
    if kind == "constant":
        parts = rest.split(",")
        if len(parts) != 2:
            raise argparse.ArgumentTypeError(f"{text!r}: constant needs V,W ({allowed})")
        v, w = _float(parts[0], "V"), _float(parts[1], "W")
        if not qolo.MIN_SPEED <= v <= qolo.MAX_SPEED:
            raise argparse.ArgumentTypeError(f"{text!r}: V = {v:g} m/s is outside Qolo's "
                                             f"[{qolo.MIN_SPEED}, {qolo.MAX_SPEED}] m/s")
        if abs(w) > qolo.MAX_TURN_RATE:
            raise argparse.ArgumentTypeError(f"{text!r}: W = {w:g} rad/s is outside Qolo's "
                                             f"±{qolo.MAX_TURN_RATE:.4f} rad/s")
        return text
    if kind == "linear-ds":
        parts = rest.split(",")
        if len(parts) not in (2, 3):
            raise argparse.ArgumentTypeError(f"{text!r}: linear-ds needs X,Y or X,Y,SPEED "
                                             f"({allowed})")
        for part, what in zip(parts, ("X", "Y", "SPEED")):
            value = _float(part, what)
        if len(parts) == 3 and not 0.0 < value <= qolo.MAX_SPEED:
            raise argparse.ArgumentTypeError(f"{text!r}: SPEED = {value:g} m/s is outside "
                                             f"(0, {qolo.MAX_SPEED}] m/s")
        return text
    if kind == "udp":
        host, colon, port = rest.rpartition(":")
        if not (colon and host and port.isdigit() and 1 <= int(port) <= 65535):
            raise argparse.ArgumentTypeError(f"{text!r}: udp needs HOST:PORT with PORT in "
                                             f"1–65535 ({allowed})")
        return text
    raise argparse.ArgumentTypeError(f"{text!r} is not a nominal source ({allowed})")


def clock_arg(text: str) -> str:
    if text == "monotonic":
        return text
    kind, _, path = text.partition(":")
    if kind != "lockstep" or not path:
        raise argparse.ArgumentTypeError(f"{text!r} is not a clock (allowed: monotonic, "
                                         "lockstep:PATH)")
    if not os.path.exists(path) or not stat.S_ISSOCK(os.stat(path).st_mode):
        raise argparse.ArgumentTypeError(f"{text!r}: {path} is not a listening UNIX socket "
                                         "(start the HIL harness first)")
    return text


def log_arg(text: str) -> str:
    parent = os.path.dirname(os.path.abspath(text))
    if os.path.isdir(text):
        raise argparse.ArgumentTypeError(f"{text!r} is a folder; give a file name")
    if not os.path.isdir(parent):
        raise argparse.ArgumentTypeError(f"{text!r}: the folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise argparse.ArgumentTypeError(f"{text!r}: the folder {parent} is not writable")
    return text


def duration_arg(text: str) -> float:
    value = _float(text, "duration")
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"{text!r}: a duration must be > 0 s")
    return value


def existing_file_arg(text: str) -> str:
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"{text!r}: no such file")
    return text


def png_arg(text: str) -> str:
    parent = os.path.dirname(os.path.abspath(text))
    if not os.path.isdir(parent):
        raise argparse.ArgumentTypeError(f"{text!r}: the folder {parent} does not exist")
    return text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"{PROG} {version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="run the 200 Hz control loop")
    run.add_argument("--bundle", required=True, type=bundle_arg,
                     help="bundle file from `jaxslide export`, or 'paper'")
    run.add_argument("--sensor", required=True, type=sensor_arg,
                     help="the Rokubi's serial device or a pyserial URL")
    run.add_argument("--baudrate", type=baudrate_arg, default=None,
                     help="serial baud rate (default: the driver's)")
    run.add_argument("--wheels", required=True, type=wheels_arg,
                     help="spidev:B.D | socket:PATH | record")
    run.add_argument("--nominal", required=True, type=nominal_arg,
                     help="constant:V,W | linear-ds:X,Y[,SPEED] | udp:HOST:PORT")
    run.add_argument("--clock", type=clock_arg, default="monotonic",
                     help="monotonic (default) | lockstep:PATH (hardware in the loop)")
    run.add_argument("--log", required=True, type=log_arg, help="JSON Lines log to write")
    run.add_argument("--duration", type=duration_arg, default=None,
                     help="stop after S seconds of loop time (default: until a signal)")
    run.add_argument("--activate", action="store_true",
                     help="calibrate and activate at start-up (else wait for the operator)")
    run.add_argument("--no-supervisor", action="store_true",
                     help="run the loop in this process, without the supervisor (debugging)")

    check = sub.add_parser("check", help="load a bundle and print what it holds")
    check.add_argument("file", type=bundle_arg, help="bundle file, or 'paper'")

    plot = sub.add_parser("plot", help="plot a log")
    plot.add_argument("log", type=existing_file_arg)
    plot.add_argument("--out", type=png_arg, default=None, help="PNG (default: LOG.png)")
    return parser


# -------------------------------------------------------------------------------------------------
# Factories, imported when needed (tests replace them)
# -------------------------------------------------------------------------------------------------

def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version
    try:
        return dist_version("jaxslide-runtime")
    except PackageNotFoundError:
        return "(source tree, not installed)"


def load_bundle_arg(value: str):
    from jaxslide_runtime import bundle
    return bundle.paper_bundle() if value == "paper" else bundle.load_bundle(value)


def make_runtime(bundle):
    from jaxslide_runtime.runtime import Runtime
    return Runtime(bundle)


def make_sensor(port: str, baudrate: int | None):
    from jaxslide_runtime.drivers.rokubi import RokubiSerial
    return RokubiSerial(port) if baudrate is None else RokubiSerial(port, baudrate=baudrate)


def make_wheels(spec: str):
    from jaxslide_runtime.drivers.qolo_wheels import QoloWheels, open_spi
    return QoloWheels(open_spi(spec))


def make_nominal(spec: str):
    from jaxslide_runtime.nominal import open_nominal
    return open_nominal(spec)


def make_odometry():
    from jaxslide_runtime.nominal import DeadReckoning
    return DeadReckoning()


def make_clock(spec: str):
    from jaxslide_runtime.clock import LockstepClock, MonotonicClock
    if spec == "monotonic":
        return MonotonicClock()
    return LockstepClock(spec.partition(":")[2])


# -------------------------------------------------------------------------------------------------
# Commands
# -------------------------------------------------------------------------------------------------

def _error(message: str) -> None:
    print(f"{PROG}: {message}", file=sys.stderr)


def cmd_check(args) -> int:
    try:
        bundle = load_bundle_arg(args.file)
    except (ValueError, OSError) as error:
        _error(f"{args.file}: refused: {error}")
        return EXIT_REFUSED
    params = bundle.params
    print(f"bundle      {args.file}")
    print(f"sha256      {bundle.sha256}")
    print(f"controller  {params.kind} (speed bound: {params.speed_bound}, hysteresis: "
          f"{'on' if params.hysteresis else 'off'}, T_s = {params.time_step * 1e3:g} ms)")
    print(f"estimator   {bundle.estimator}")
    print(f"loop rate   {bundle.loop_rate:g} Hz")
    print(f"sensor      {bundle.sensor_frame}")
    print("gains")
    for name, value in vars(params.sliding).items():
        unit = qolo.GAIN_UNITS.get(name, "")
        lo, hi = qolo.GAIN_RANGES.get(name, (None, None))
        span = f"   (range {lo:g}–{hi:g})" if lo is not None else ""
        print(f"  {name:<20} {value:10.4g} {unit:<5}{span}")
    print("limits")
    for name, value in vars(params.limits).items():
        print(f"  {name:<26} {value:10.4g}")
    print("provenance")
    print(json.dumps(bundle.provenance, indent=2, sort_keys=True, default=str))
    return 0


def cmd_plot(args) -> int:
    from jaxslide_runtime.log import plot_log
    out = args.out or os.path.splitext(args.log)[0] + ".png"
    try:
        plot_log(args.log, out)
    except ImportError as error:
        _error(str(error))
        return EXIT_REFUSED
    except ValueError as error:
        _error(f"{args.log}: {error}")
        return EXIT_REFUSED
    print(out)
    return 0


class _Devices(NamedTuple):
    bundle: object
    wheels: object


def _open_supervised(args) -> _Devices | int:
    """What the supervisor holds: the validated bundle and the wheel output (disabled)."""
    try:
        bundle = load_bundle_arg(args.bundle)
    except (ValueError, OSError) as error:
        _error(f"--bundle {args.bundle}: refused: {error}")
        return EXIT_REFUSED
    try:
        wheels = make_wheels(args.wheels)
    except (ValueError, OSError) as error:
        _error(f"--wheels {args.wheels}: cannot open the wheel output: {error}")
        return EXIT_REFUSED
    wheels.disable()
    return _Devices(bundle, wheels)


def run_loop(args, bundle, wheels, supervisor_pid: int | None) -> int:
    """The loop process: open the rest, run, report. Returns the exit code."""
    from jaxslide_runtime.log import LogWriter
    from jaxslide_runtime.loop import ControlLoop

    try:
        runtime = make_runtime(bundle)
        sensor = make_sensor(args.sensor, args.baudrate)
        nominal = make_nominal(args.nominal)
        odometry = make_odometry()
        clock = make_clock(args.clock)
    except (ValueError, OSError) as error:
        _error(f"cannot start the loop: {type(error).__name__}: {error}")
        return EXIT_NOT_STARTED
    log = LogWriter(args.log)
    try:
        loop = ControlLoop(runtime, sensor, wheels, nominal, clock, log, odometry=odometry,
                           supervisor_pid=supervisor_pid,
                           header={"argv": sys.argv, "supervisor_pid": supervisor_pid,
                                   "sensor": args.sensor, "wheels": args.wheels,
                                   "nominal": args.nominal, "clock": args.clock})
        loop.install_signal_handlers()
        result = loop.run(duration=args.duration, activate=args.activate)
        loop.restore_signal_handlers()
    finally:
        log.close()
        close = getattr(clock, "close", None)
        if close is not None:
            close()
    if result.exit_code >= 128:
        _error(f"{result.reason}: zero command, outputs disabled, log flushed ({args.log})")
    elif result.exit_code:
        _error(f"the loop ended in {result.state.value}: {result.reason} (see {args.log})")
    return result.exit_code


#: Exit codes with which the loop process ends on its own terms.
_CLEAN_EXITS = {0, 3, 4, 128 + signal.SIGINT, 128 + signal.SIGTERM}


def _supervise(args, devices: _Devices) -> int:
    wheels = devices.wheels
    sys.stdout.flush()
    sys.stderr.flush()
    parent = os.getpid()
    child = os.fork()
    if child == 0:  # the loop process
        code = 1
        try:
            for signum in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1, signal.SIGHUP):
                signal.signal(signum, signal.SIG_DFL)
            code = run_loop(args, devices.bundle, wheels, supervisor_pid=parent)
        except BaseException:
            traceback.print_exc()
            code = 1
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)

    def forward(signum, frame):
        try:
            os.kill(child, signal.SIGTERM if signum == signal.SIGHUP else signum)
        except ProcessLookupError:
            pass

    previous = {s: signal.signal(s, forward)
                for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1, signal.SIGHUP)}
    try:
        _, status = os.waitpid(child, 0)  # PEP 475: resumed after a forwarded signal
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if os.WIFSIGNALED(status):
        how, code = f"killed by {signal.Signals(os.WTERMSIG(status)).name}", 128 + os.WTERMSIG(status)
    else:
        code = os.WEXITSTATUS(status)
        how = f"exited with code {code}"
    abnormal = os.WIFSIGNALED(status) or code not in _CLEAN_EXITS
    # Zero and disabled whatever happened (the loop did it already unless it died).
    try:
        wheels.write(0.0, 0.0)
    except Exception:
        pass
    wheels.disable()
    if abnormal:
        from jaxslide_runtime.log import append_record
        try:
            append_record(args.log, {"type": "event", "event": "supervisor", "t": None,
                                     "k": None, "pid": child, "reason": how,
                                     "reaction": "zero command, outputs disabled by the "
                                                 "supervisor"})
        except OSError as error:
            _error(f"could not append to {args.log}: {error}")
        _error(f"the control loop (pid {child}) {how}; the supervisor zeroed and disabled "
               f"the wheel outputs (log {args.log})")
    wheels.close()
    return code


def cmd_run(args) -> int:
    devices = _open_supervised(args)
    if isinstance(devices, int):
        return devices
    if args.no_supervisor:
        try:
            return run_loop(args, devices.bundle, devices.wheels, supervisor_pid=None)
        finally:
            devices.wheels.close()
    return _supervise(args, devices)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return {"run": cmd_run, "check": cmd_check, "plot": cmd_plot}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
