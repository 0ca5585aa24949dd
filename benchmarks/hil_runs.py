"""Hardware-in-the-loop runs (``jaxslide hil``, lockstep): Experiment A collisions with the
paper's gains and with exported tuned gains at the paper's four speeds, beside the JAX
simulation of the same scenario, and every fault the harness injects; prints a table and writes
JSON (issue 12 §6). ``--plant mujoco``: the same runs on MuJoCo's C engine, beside the MJX
simulation (issue 13), with each run's plant time per control period.

    python benchmarks/hil_runs.py [--plant planar|mujoco] [--tuned RUN/gains.json] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxslide.export import export  # noqa: E402
from jaxslide.hil import FAULTS, PLANTS, REFERENCE_BACKEND, HilScenario, run_hil  # noqa: E402

SPEEDS = (0.5, 0.75, 1.0, 1.25)
METRICS = ("peak_force", "onset_time", "transient_time", "mean_force", "std_force", "passed")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tuned", default=str(ROOT / "benchmarks/results/tune_gpu_h100/gains.json"),
                        help="a tuning run's gains.json (default: the H100 tuning run's)")
    parser.add_argument("--horizon", type=float, default=6.0)
    parser.add_argument("--plant", default="planar", choices=PLANTS,
                        help="the HIL plant (default planar)")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    rows, faults = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tuned = str(Path(tmp) / "tuned.npz")
        export(args.tuned, tuned, estimator="raw", log=lambda *_: None)
        for name, bundle in (("paper", "paper"), ("tuned", tuned)):
            for speed in SPEEDS:
                s = run_hil(bundle, HilScenario(speed=speed, horizon=args.horizon),
                            Path(tmp) / f"{name}_{speed}", plant=args.plant)
                row = {"gains": name, "speed": speed, "exit": s["runtime_exit_code"],
                       "hil": {k: s["hil"][k] for k in METRICS},
                       "jax": {k: s["jax"][k] for k in METRICS}, "differences": s["differences"],
                       "jax_backend": s["jax_backend"], "plant_period_ms": s["plant_period_ms"],
                       "loop_compilations": s["loop_compilations"]}
                rows.append(row)
                print(json.dumps(row))
        for fault in FAULTS[1:]:
            s = run_hil("paper", HilScenario(speed=1.0, horizon=3.5), Path(tmp) / fault,
                        fault=fault, fault_at=2.0, compare=False, plant=args.plant)
            events = [e for e in s["log_events"] if e.get("event") in ("fault", "supervisor")]
            row = {"fault": fault, "exit": s["runtime_exit_code"],
                   "periods_to_zero_command": s["periods_to_zero_command"],
                   "periods_to_stopped": s["periods_to_stopped"],
                   "zero_to_end": s["command_zero_to_end"],
                   "logged": [e.get("fault") or e.get("reason") for e in events][:3],
                   "log_cycles": s["log_cycles"], "log_skipped_lines": s["log_skipped_lines"]}
            faults.append(row)
            print(json.dumps(row))
    result = {"plant": args.plant, "jax_backend": REFERENCE_BACKEND[args.plant],
              "collisions": rows, "faults": faults, "tuned_gains": args.tuned,
              "machine": platform.platform(), "python": platform.python_version()}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
