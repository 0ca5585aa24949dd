"""The loop's structured log: one JSON object per line (JSON Lines), every cycle and every event.

Records (the ``type`` field says which):

- ``header`` (first line): ``schema`` = :data:`SCHEMA`, ``version``, the bundle's ``sha256``,
  ``estimator``, ``gains``, ``limits``, ``period`` [s], software ``versions``, ``pid`` of the
  loop process, ``started`` (UTC, ISO 8601; provenance only, the loop never reads wall time).
- ``cycle`` (one per control period): ``t`` loop-clock time [s]; ``k`` cycle index; ``state``
  lifecycle state; ``mode`` (``control``, ``calibrate``, ``stop``, ``idle``); inputs ``wrench``
  (6,) raw sensor wrench in S [N, N·m] (null without a fresh frame), ``nominal`` (2,) (v_u, ω_u)
  [m/s, rad/s], ``age`` of the newest valid frame [s] (null before the first); ``estimate`` (3,)
  (F_xS, F_yS, M_zS) [N, N, N·m]; ``force`` F_c [N]; ``angle`` γ [rad]; ``active``; ``command``
  (2,) (v, ω) written to the wheels [m/s, rad/s]; timing ``late`` (start lateness against the
  deadline [s]) and ``duration`` (the cycle's work, read to log [s]); ``overruns`` so far;
  ``faults`` as names (empty list when healthy).
- ``event``: ``event`` = ``transition`` (``from``, ``to``, ``ok``, ``reason``),
  ``calibration`` (``ok``, ``offset`` (6,), ``reason``, ``samples``), ``stopped``, ``fault``
  (``fault`` name, ``reaction``, ``detail``), ``shutdown``, ``supervisor`` (written by the
  supervisor process after the loop process died).

Non-finite numbers appear as Python's ``json`` writes them (``NaN``, ``Infinity``), which
:func:`read_log` (and most JSON Lines readers) read back.

Durability: the file is flushed to the operating system at least every :data:`FLUSH_INTERVAL`
of loop time (and every :data:`FLUSH_RECORDS` records), and at once after every event, so a
killed process (SIGKILL, a crash) loses at most the records of the last 0.5 s, and never an
event. Data handed to the kernel survives the process; only a power cut can lose it, and the
loop does not ``fsync`` every cycle because a flash write can take tens of milliseconds, which
would itself overrun the 5 ms period (``close`` does fsync).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Any

SCHEMA = "jaxslide-runtime-log"
SCHEMA_VERSION = 1

#: Longest loop time between two flushes [s]; a SIGKILL loses at most this much.
FLUSH_INTERVAL = 0.5
#: Most records between two flushes (0.5 s of cycles at 200 Hz), whatever the clock does.
FLUSH_RECORDS = 100


def _jsonable(value: Any) -> Any:
    """NumPy arrays and scalars, enums and tuples as plain JSON values."""
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if hasattr(value, "name") and hasattr(value, "value"):  # an enum member
        return value.name
    return value


class LogWriter:
    """Appends records to a JSON Lines file; see the module docstring for the records.

    ``cycle(record)`` buffers and flushes on the time/record budget; ``event(...)`` flushes at
    once. Writing never raises into the loop: an OS error (disk full, the file gone) is kept in
    ``error`` and counted in ``write_errors``, and the loop goes on controlling the robot.
    """

    def __init__(self, path: str | os.PathLike, flush_interval: float = FLUSH_INTERVAL,
                 flush_records: int = FLUSH_RECORDS):
        self.path = os.fspath(path)
        self.flush_interval = flush_interval
        self.flush_records = flush_records
        self._file = open(self.path, "w", encoding="utf-8", buffering=1 << 16)
        self._last_flush_time = -math.inf
        self._unflushed = 0
        self.records = 0
        self.write_errors = 0
        self.error: OSError | None = None

    def _write(self, record: dict) -> None:
        if self._file is None:
            return
        try:
            self._file.write(json.dumps(_jsonable(record), separators=(",", ":")) + "\n")
            self.records += 1
            self._unflushed += 1
        except (OSError, ValueError) as error:  # ValueError: the file was closed under us
            self.write_errors += 1
            self.error = error if isinstance(error, OSError) else OSError(str(error))

    def flush(self, now: float | None = None) -> None:
        if self._file is None:
            return
        try:
            self._file.flush()
        except (OSError, ValueError) as error:
            self.write_errors += 1
            self.error = error if isinstance(error, OSError) else OSError(str(error))
        self._unflushed = 0
        if now is not None:
            self._last_flush_time = now

    def header(self, **fields) -> None:
        self._write({"type": "header", "schema": SCHEMA, "version": SCHEMA_VERSION, **fields})
        self.flush()

    def cycle(self, record: dict) -> None:
        """One cycle record (``t`` [s] is its loop time, which drives the flush budget)."""
        self._write({"type": "cycle", **record})
        now = record.get("t")
        if (self._unflushed >= self.flush_records
                or (isinstance(now, (int, float)) and now - self._last_flush_time
                    >= self.flush_interval)):
            self.flush(now)
        elif self._last_flush_time == -math.inf and isinstance(now, (int, float)):
            self._last_flush_time = now

    def event(self, event: str, t: float | None = None, k: int | None = None, **fields) -> None:
        """An event record, flushed at once (it must survive whatever comes next)."""
        self._write({"type": "event", "event": event, "t": t, "k": k, **fields})
        self.flush(t)

    def close(self) -> None:
        if self._file is None:
            return
        try:
            self._file.flush()
            os.fsync(self._file.fileno())
        except (OSError, ValueError):
            self.write_errors += 1
        try:
            self._file.close()
        except OSError:
            pass
        self._file = None


def append_record(path: str | os.PathLike, record: dict) -> None:
    """Append one record to a log another process wrote (the supervisor, after the loop process
    died). If that process was killed mid-line, the partial line is ended first, so the new
    record stands on a line of its own. Synced to disk before returning."""
    fd = os.open(os.fspath(path), os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        size = os.fstat(fd).st_size
        prefix = b""
        if size:
            with open(os.fspath(path), "rb") as existing:
                existing.seek(size - 1)
                if existing.read(1) != b"\n":
                    prefix = b"\n"
        os.write(fd, prefix + (json.dumps(_jsonable(record)) + "\n").encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclasses.dataclass
class LogContents:
    """A log read back.

    header: the header record (None if the file has none)
    cycles: the cycle records, in order;  events: the event records, in order
    records: every record, in file order
    skipped: partial lines skipped (a process killed mid-write leaves one)
    """

    header: dict | None
    cycles: list
    events: list
    records: list
    skipped: int


def read_log(path: str | os.PathLike) -> LogContents:
    """Read a log written by :class:`LogWriter`.

    A line that is not valid JSON is skipped and counted in ``skipped`` only where a killed
    writer leaves one: as the last line, or just before the records the supervisor appended
    after the kill. Anywhere else it is corruption, and a ``ValueError`` names the line.
    """
    with open(os.fspath(path), "r", encoding="utf-8", errors="replace") as f:
        lines = f.read().split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    parsed: list[tuple[int, dict | None]] = []
    for number, line in enumerate(lines, start=1):
        try:
            record = json.loads(line)
            if not isinstance(record, dict):
                raise ValueError("not an object")
        except ValueError:
            record = None
        parsed.append((number, record))
    records, skipped = [], 0
    for i, (number, record) in enumerate(parsed):
        if record is not None:
            records.append(record)
            continue
        rest = [r for _, r in parsed[i + 1:]]
        if all(r is not None and r.get("event") == "supervisor" for r in rest):
            skipped += 1
            continue
        raise ValueError(f"{os.fspath(path)}, line {number}: not a JSON object and not the "
                         "last line (a corrupted log, not one cut short by a kill)")
    header = next((r for r in records if r.get("type") == "header"), None)
    return LogContents(header=header,
                       cycles=[r for r in records if r.get("type") == "cycle"],
                       events=[r for r in records if r.get("type") == "event"],
                       records=records, skipped=skipped)


def _series(cycles: list, key: str, index: int | None = None) -> list:
    out = []
    for c in cycles:
        value = c.get(key)
        if index is not None:
            value = value[index] if isinstance(value, list) and len(value) > index else None
        out.append(math.nan if value is None else value)
    return out


def plot_log(path: str | os.PathLike, out_png: str | os.PathLike) -> str:
    """Draw a log: contact force F_c with the F_n and F_a lines, contact angle γ, commanded
    v and ω, and the lifecycle state with the faults, over loop time. Returns ``out_png``.

    Needs matplotlib (``pip install jaxslide-runtime[plot]``); without it, ImportError says so.
    """
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as error:
        raise ImportError("plotting a log needs matplotlib: pip install "
                          "'jaxslide-runtime[plot]'") from error
    log = read_log(path)
    cycles = log.cycles
    t = _series(cycles, "t")
    gains = (log.header or {}).get("gains", {}) or {}
    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(10, 9),
                             gridspec_kw={"height_ratios": [3, 2, 3, 2]})
    ax_force, ax_angle, ax_cmd, ax_state = axes

    ax_force.plot(t, _series(cycles, "force"), label="F_c", color="C0")
    for name, label, style in (("force_limit", "F_n", "--"), ("activation_force", "F_a", ":")):
        if isinstance(gains.get(name), (int, float)):
            ax_force.axhline(gains[name], color="k", linestyle=style, linewidth=1,
                             label=f"{label} = {gains[name]:g} N")
    ax_force.set_ylabel("contact force [N]")
    ax_force.legend(loc="upper right", fontsize="small")

    ax_angle.plot(t, _series(cycles, "angle"), color="C1")
    ax_angle.set_ylabel("γ [rad]")

    ax_cmd.plot(t, _series(cycles, "command", 0), label="v [m/s]", color="C2")
    ax_cmd.plot(t, _series(cycles, "command", 1), label="ω [rad/s]", color="C3")
    ax_cmd.plot(t, _series(cycles, "nominal", 0), label="v_u [m/s]", color="C2", alpha=0.4,
                linestyle="--")
    ax_cmd.set_ylabel("command")
    ax_cmd.legend(loc="upper right", fontsize="small")

    states = ["UNCONFIGURED", "INACTIVE", "ACTIVE", "ERROR", "FINALIZED"]
    level = [states.index(c["state"]) if c.get("state") in states else math.nan for c in cycles]
    ax_state.step(t, level, where="post", color="k")
    ax_state.set_yticks(range(len(states)), states, fontsize="small")
    fault_times = [(c["t"], ",".join(c["faults"])) for c in cycles if c.get("faults")]
    for event in log.events:
        if event.get("event") in ("fault", "supervisor") and event.get("t") is not None:
            fault_times.append((event["t"], event.get("fault") or event.get("event")))
    for ft, _name in fault_times:
        ax_state.axvline(ft, color="r", alpha=0.3, linewidth=1)
    seen = set()
    for ft, name in fault_times:
        if name not in seen:
            seen.add(name)
            ax_state.annotate(name, (ft, len(states) - 0.4), fontsize="x-small", color="r",
                              va="bottom", ha="left")
    ax_state.set_ylim(-0.5, len(states) + 0.8)
    ax_state.set_ylabel("state / faults")
    ax_state.set_xlabel("loop time [s]")
    ax_force.set_title(f"{os.path.basename(os.fspath(path))}: {len(cycles)} cycles"
                       + (f", {log.skipped} truncated line skipped" if log.skipped else ""))
    fig.tight_layout()
    fig.savefig(os.fspath(out_png), dpi=100)
    plt.close(fig)
    return os.fspath(out_png)
