"""Fuzz the Rokubi frame parser: a long realistic stream of corrupted frames interleaved with
good ones, fed through ``FrameParser`` in chunks of random sizes (issue 12 §3).

The stream is what a 400 Hz Rokubi (2.5 ms timestamp steps, ±2 µs jitter, random contact
wrenches, a slowly drifting board temperature) sends through a bad
link: runs of 1..4 good frames, each run followed by one corrupted frame, in equal shares of
every kind of ``corrupt_frame`` (1..3 bit flips, bursts of up to 16 bits, dropped and inserted
bytes, random garbage, truncations, CRC-valid frames with NaN/inf/absurd values or reserved
status bits; and, measured apart, 4..8 bit flips and in-place noise over 3..16 bytes) or a
replay of one of the last ten good frames; now and then the sensor resets (its counter
restarts) or the link loses 21..400 frames (a timestamp gap); the µs counter wraps at 2³² on
the way.

A frame is *corrupted-accepted* when the parser hands out a frame whose 37 bytes are not
exactly one of the good frames sent, from damage the format detects by design
(``DETECTED_KINDS``, replays); *out-of-order* when it hands out a good frame that is not newer
(in sending order) than the previous one handed out (a replay or a duplicate). Both must be 0,
as must the exceptions. *beyond_crc_accepted* counts the in-place errors of ``BEYOND_CRC_KINDS``
handed out: a CRC-16 misses ≈ 2⁻¹⁶ of them, and those whose status, values and timestamp stay
plausible (mantissa bits) cannot be told from good frames by any check in the frame; their
expected number is reported beside (an upper bound: 2⁻¹⁶ per such frame sent).

Used by ``benchmarks/fuzz_runtime.py`` (``from fuzz_frames import fuzz_frames``) and as a
script: ``python benchmarks/fuzz_frames.py --count 1000000`` prints JSON.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
from jaxslide_runtime.drivers.rokubi import (
    BEYOND_CRC_KINDS,
    DETECTED_KINDS,
    FRAME_SIZE,
    FrameParser,
    corrupt_frame,
    crc16_x25,
)

PERIOD_US = 2500  # 400 Hz (sinc length 128)
JITTER_US = 2
GOOD_RUN = (1, 4)  # good frames between two corrupted ones (inclusive)
RESET_PROBABILITY = 2e-4  # per corrupted frame: the sensor restarts its counter after it
GAP_PROBABILITY = 2e-4  # per corrupted frame: the link loses 21..400 frames after it
GAP_FRAMES = (21, 400)
MAX_CHUNK = 1024  # chunk sizes are log-uniform in [1, MAX_CHUNK] bytes
BLOCK = 20_000  # corrupted frames generated per block (bounded memory)
KINDS = DETECTED_KINDS + ("replay",) + BEYOND_CRC_KINDS

_FRAME_DTYPE = np.dtype(
    [("header", "u1"), ("status", "<u2"), ("wrench", "<f4", (6,)), ("timestamp", "<u4"),
     ("temperature", "<f4"), ("crc", "<u2")]
)
assert _FRAME_DTYPE.itemsize == FRAME_SIZE


def _x25_table() -> np.ndarray:
    table = np.zeros(256, dtype=np.uint16)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        table[i] = c
    return table


_X25_TABLE = _x25_table()


def _good_frames(rng: np.random.Generator, timestamps: np.ndarray, temperatures: np.ndarray) -> list[bytes]:
    """Frames with random contact wrenches at ``timestamps`` (uint32 µs) and ``temperatures``
    [°C], CRCs computed vectorised (table-driven X-25, checked against ``crc16_x25`` on the
    first frame)."""
    n = len(timestamps)
    frames = np.zeros(n, dtype=_FRAME_DTYPE)
    frames["header"] = 0xAA
    scale = np.array([40.0, 40.0, 20.0, 3.0, 3.0, 3.0])
    frames["wrench"] = rng.normal(size=(n, 6)) * scale
    frames["timestamp"] = timestamps
    frames["temperature"] = temperatures
    raw = frames.view(np.uint8).reshape(n, FRAME_SIZE)
    crc = np.full(n, 0xFFFF, dtype=np.uint16)
    for col in range(1, FRAME_SIZE - 2):
        crc = (crc >> 8) ^ _X25_TABLE[(crc ^ raw[:, col]) & 0xFF]
    frames["crc"] = crc ^ 0xFFFF
    blob = frames.tobytes()
    out = [blob[i * FRAME_SIZE : (i + 1) * FRAME_SIZE] for i in range(n)]
    if n and crc16_x25(out[0][1:35]) != int.from_bytes(out[0][35:], "little"):
        raise AssertionError("vectorised CRC differs from crc16_x25")
    return out


def fuzz_frames(count: int, seed: int) -> dict:
    """Send at least ``count`` corrupted frames of the detected kinds (and replays), with
    the beyond-CRC kinds on top in the same share each and ~2.5 good frames per corrupted
    one, through a FrameParser; the counts as a JSON-ready dict (see the module docstring)."""
    rng = np.random.default_rng(seed)
    parser = FrameParser()
    start = time.perf_counter()
    parse_seconds = 0.0
    total_bytes = 0
    good_sent = corrupted_sent = 0
    good_accepted = corrupted_accepted = out_of_order = exceptions = 0
    resets_injected = gaps_injected = noops_replaced = 0
    by_kind = dict.fromkeys(KINDS, 0)
    faults_seen = 0
    counter = int(rng.integers(0, 2**32))  # the sensor's counter, unwrapped here
    index = 0  # sending order of good frames
    slot_count = 0  # frames the sensor produced so far
    last_accepted_index = -1
    previous_block: dict[bytes, int] = {}
    previous_beyond: set[bytes] = set()
    beyond_sent = beyond_accepted = 0
    recent: list[bytes] = []
    remaining = count
    detected_share = 1.0 - len(BEYOND_CRC_KINDS) / len(KINDS)
    while remaining > 0:
        m = min(BLOCK, math.ceil(remaining / detected_share) + 16)
        runs = rng.integers(GOOD_RUN[0], GOOD_RUN[1] + 1, size=m)
        slots = int(runs.sum()) + m  # every corrupted frame replaces a frame the sensor sent
        steps = PERIOD_US + rng.integers(-JITTER_US, JITTER_US + 1, size=slots)
        corrupted_slot = np.cumsum(runs + 1) - 1
        kinds = rng.integers(0, len(KINDS), size=m)
        detected_in_block = int(np.count_nonzero(kinds < len(KINDS) - len(BEYOND_CRC_KINDS)))
        remaining -= detected_in_block
        events = rng.random(size=(m, 2))
        stamps = counter + np.cumsum(steps)
        for j in np.nonzero(events[:, 1] < GAP_PROBABILITY)[0]:
            s = corrupted_slot[j] + 1
            if s < slots:
                stamps[s:] += PERIOD_US * int(rng.integers(GAP_FRAMES[0], GAP_FRAMES[1] + 1))
                gaps_injected += 1
        for j in np.nonzero(events[:, 0] < RESET_PROBABILITY)[0]:
            s = corrupted_slot[j] + 1
            if s < slots:
                stamps[s:] += int(rng.integers(0, 1_000_000)) - int(stamps[s])
                resets_injected += 1
        counter = int(stamps[-1])
        # The board temperature drifts slowly (±5 °C over 10 min) with 0.05 °C of noise.
        minutes = (slot_count + np.arange(slots)) * PERIOD_US * 1e-6 / 60.0
        temperatures = 30.0 + 5.0 * np.sin(2 * np.pi * minutes / 10.0) + 0.05 * rng.normal(size=slots)
        slot_count += slots
        frames = _good_frames(rng, (stamps % 2**32).astype(np.uint32), temperatures)

        is_corrupted = np.zeros(slots, dtype=bool)
        is_corrupted[corrupted_slot] = True
        kind_of = dict(zip(corrupted_slot.tolist(), kinds.tolist()))
        pieces = []
        block_index: dict[bytes, int] = {}
        beyond: set[bytes] = set()
        for s in range(slots):
            frame = frames[s]
            if not is_corrupted[s]:
                pieces.append(frame)
                block_index[frame] = index
                index += 1
                recent.append(frame)
                if len(recent) > 10:
                    del recent[0]
                continue
            kind = KINDS[kind_of[s]]
            by_kind[kind] += 1
            if kind == "replay":
                pieces.append(recent[int(rng.integers(0, len(recent)))] if recent else frame[:-1])
            else:
                pieces.append(corrupt_frame(frame, rng, kind))
                if kind in BEYOND_CRC_KINDS:
                    beyond.add(pieces[-1])
                    beyond_sent += 1
        # A corruption can leave the stream unchanged: dropping a frame's last byte when it
        # equals the next header (0xAA), or its header when the previous frame ends in 0xAA.
        # The parser then rightly accepts the original; such a slot gets one bit flip instead.
        for s in corrupted_slot.tolist():
            window = pieces[s - 1][-FRAME_SIZE:] if s else b""
            window += pieces[s] + (pieces[s + 1][:FRAME_SIZE] if s + 1 < slots else b"")
            if frames[s] in window:
                pieces[s] = corrupt_frame(frames[s], rng, "bitflip")
                noops_replaced += 1
        good_sent += slots - m
        corrupted_sent += detected_in_block
        stream = b"".join(pieces)
        total_bytes += len(stream)

        sizes = np.exp(rng.uniform(0.0, math.log(MAX_CHUNK), size=2 * len(stream) // 16 + 16))
        bounds = np.cumsum(sizes.astype(np.int64) + 1)
        bounds = bounds[bounds < len(stream)].tolist() + [len(stream)]
        accepted = []
        t0 = time.perf_counter()
        lo = 0
        for hi in bounds:
            try:
                accepted += parser.feed(stream[lo:hi])
            except Exception:  # noqa: BLE001 - counted: the loop must never see one
                exceptions += 1
            lo = hi
        faults_seen |= int(parser.take_faults())
        parse_seconds += time.perf_counter() - t0

        for f in accepted:
            i = block_index.get(f.raw)
            if i is None:
                i = previous_block.get(f.raw)
            if i is None:
                if f.raw in beyond or f.raw in previous_beyond:
                    beyond_accepted += 1
                else:
                    corrupted_accepted += 1
                continue
            if i <= last_accepted_index:
                out_of_order += 1
                continue
            last_accepted_index = i
            good_accepted += 1
        previous_block = block_index
        previous_beyond = beyond

    from jaxslide_runtime.interfaces import SensorFault

    return {
        "seed": seed,
        "frames_good_sent": good_sent,
        "frames_corrupted_sent": corrupted_sent,
        "corrupted_by_kind": by_kind,
        "sensor_resets_injected": resets_injected,
        "timestamp_gaps_injected": gaps_injected,
        "no_op_corruptions_replaced": noops_replaced,
        "good_accepted": good_accepted,
        "good_accepted_fraction": good_accepted / max(good_sent, 1),
        "corrupted_accepted": corrupted_accepted,
        "out_of_order_accepted": out_of_order,
        "beyond_crc_sent": beyond_sent,
        "beyond_crc_accepted": beyond_accepted,
        "beyond_crc_expected_at_most": beyond_sent / 65536,
        "exceptions": exceptions,
        "bytes": total_bytes,
        "parse_seconds": parse_seconds,
        "bytes_per_second": total_bytes / max(parse_seconds, 1e-9),
        "frames_per_second": (good_sent + corrupted_sent + beyond_sent) / max(parse_seconds, 1e-9),
        "total_seconds": time.perf_counter() - start,
        "faults_seen": [flag.name for flag in SensorFault if flag & faults_seen],
        "parser": parser.counters(),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=1_000_000, help="corrupted frames to send")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="also write the result to this file")
    args = parser.parse_args(argv)
    result = fuzz_frames(args.count, args.seed)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")
    ok = result["corrupted_accepted"] == 0 and result["out_of_order_accepted"] == 0 and result["exceptions"] == 0
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
