"""Garbage through the robot runtime: ≥ 10⁶ corrupted samples through ``Runtime.step`` and ≥ 10⁶
corrupted Rokubi frames through the serial parser; prints and writes JSON (issue 12 §3).

Every count it reports must be 0: NaN commands, commands outside the limits or beyond the
acceleration limit of the previous one, exceptions, and corrupted frames accepted.

    python benchmarks/fuzz_runtime.py [--samples 1000000] [--frames 1000000] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "deploy"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from jaxslide_runtime import bundle as rt_bundle  # noqa: E402
from jaxslide_runtime import sliding_ds as rt  # noqa: E402
from jaxslide_runtime.runtime import Runtime  # noqa: E402

#: Special values mixed into the samples.
SPECIAL = np.array([np.nan, np.inf, -np.inf, 1e300, -1e300, 5e-324, -5e-324, 2.2e-308, 0.0,
                    -0.0, 1e-300, 3.4e38, 15.0, 45.0, 1e6])
#: Sample kinds: (weight, name).
KINDS = ("normal", "special", "mixed", "short", "long", "stale", "huge_nominal", "text")


def lstm_bundle(rng) -> rt_bundle.Bundle:
    arrays = {k: rng.normal(0, 0.3, s).astype(np.float32)
              for k, s in rt_bundle.lstm_weight_shapes().items()}
    arrays["input_scale"] = np.full(6, 40.0, np.float32)
    arrays["output_scale"] = np.array([80.0, 80.0, 8.0], np.float32)
    m = rt_bundle.build_manifest(rt.ControllerParams(), "lstm", arrays, {"source": "fuzz"})
    m["content_sha256"] = rt_bundle.content_hash(m, arrays)
    return rt_bundle.check_manifest(m, arrays, "fuzz")


def fuzz_samples(count: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    bundles = {"raw": rt_bundle.paper_bundle(), "lstm": lstm_bundle(rng)}
    out = {"samples": 0, "nan_commands": 0, "out_of_limit_commands": 0,
           "over_acceleration_commands": 0, "exceptions": 0, "faulted_steps": 0,
           "kinds": {k: 0 for k in KINDS}}
    start = time.perf_counter()
    per_runtime = 1000
    for estimator, b in bundles.items():
        lim, dt = b.params.limits, b.params.time_step
        n = count // len(bundles)
        t = 0.0
        runtime = None
        for i in range(n):
            if i % per_runtime == 0:
                runtime = Runtime(b)
                runtime.set_offset(rng.normal(0, 3, 6))
                runtime.reset(rng.uniform(-1, 1, 2))
            kind = KINDS[rng.integers(len(KINDS))]
            out["kinds"][kind] += 1
            wrench = rng.normal(0, 60, 6)
            nominal = rng.uniform(-2, 2, 2)
            t += dt
            now = t
            if kind == "special":
                wrench = rng.choice(SPECIAL, 6)
                nominal = rng.choice(SPECIAL, 2)
            elif kind == "mixed":
                wrench[rng.integers(6)] = rng.choice(SPECIAL)
                if rng.random() < 0.3:  # not a huge finite time: every later step is stale
                    now = rng.choice([np.nan, np.inf, -np.inf, -1e300, 0.0, 5e-324])
            elif kind == "short":
                wrench = wrench[: rng.integers(0, 6)]
            elif kind == "long":
                wrench = np.concatenate([wrench, [1.0]])
            elif kind == "stale":
                now = t - rng.uniform(0, 1) * dt * rng.integers(0, 5)
            elif kind == "huge_nominal":
                nominal = rng.choice([-1, 1], 2) * 10.0 ** rng.uniform(0, 300, 2)
            elif kind == "text":
                wrench = "garbage"
            previous = runtime.command
            try:
                cmd = runtime.step(wrench, nominal, now)
            except Exception:  # noqa: BLE001 - counted: must be 0
                out["exceptions"] += 1
                continue
            out["samples"] += 1
            v, w = cmd.linear, cmd.angular
            if not (math.isfinite(v) and math.isfinite(w)):
                out["nan_commands"] += 1
            elif not (lim.min_speed <= v <= lim.max_speed and abs(w) <= lim.max_turn_rate):
                out["out_of_limit_commands"] += 1
            elif (abs(v - previous[0]) > lim.max_acceleration * dt * (1 + 1e-12)
                  or abs(w - previous[1]) > lim.max_angular_acceleration * dt * (1 + 1e-12)):
                out["over_acceleration_commands"] += 1
            out["faulted_steps"] += bool(cmd.faults)
    out["seconds"] = time.perf_counter() - start
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    if args.samples < 0 or args.frames < 0:
        parser.error("--samples and --frames must be ≥ 0")
    from fuzz_frames import fuzz_frames

    result = {"runtime_step": fuzz_samples(args.samples, args.seed),
              "frames": fuzz_frames(args.frames, args.seed),
              "machine": platform.platform(), "processor": platform.processor(),
              "python": platform.python_version(), "numpy": np.__version__}
    text = json.dumps(result, indent=1)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    s, f = result["runtime_step"], result["frames"]
    bad = (s["nan_commands"] + s["out_of_limit_commands"] + s["over_acceleration_commands"]
           + s["exceptions"] + f["corrupted_accepted"] + f["out_of_order_accepted"]
           + f["exceptions"])
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
