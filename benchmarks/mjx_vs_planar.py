"""The MJX backend against the planar one on the paper's Experiment A: every metric, side by
side, per speed (issue 13's cross-check; what each model leaves out is in the README, "The
MJX backend").

Both run ``run_paper_speeds`` (the paper's four speeds, 30° impacts on a braced adult, jittered
as ``jaxslide experiment paper-speeds`` does) with the sliding DS and the ideal estimator, the
same scenarios and seed; the MJX run is the same MJCF ``jaxslide.model.mjx_backend`` steps
(the bumper on its mount, read by MuJoCo's F/T sensor). Printed: per speed the mean over the
repetitions of every metric of SPEC §7 in both, and the difference; written as JSON with the
device and versions.

    python benchmarks/mjx_vs_planar.py [--repetitions 5] [--horizon 10] [--json FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "deploy"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_sim import device_info, versions, write_json  # noqa: E402
from jaxslide.experiments.paper_speeds import PAPER_SPEEDS, paper_speed_scenarios  # noqa: E402
from jaxslide.metrics import METRIC_NAMES, METRIC_UNITS  # noqa: E402
from jaxslide.simulate import SimConfig, SimParams, simulate  # noqa: E402

BACKENDS = ("planar", "mjx")


def run(repetitions: int, horizon: float, seed: int) -> dict:
    scenarios = paper_speed_scenarios(repetitions, seed)
    speeds = np.repeat(np.asarray(PAPER_SPEEDS), repetitions)
    metrics, seconds = {}, {}
    for backend in BACKENDS:
        config = SimConfig(horizon=horizon, backend=backend)
        t0 = time.perf_counter()
        m = jax.device_get(simulate(SimParams(), scenarios, config).metrics)
        seconds[backend] = time.perf_counter() - t0  # compilation included
        metrics[backend] = {k: np.asarray(getattr(m, k), float) for k in METRIC_NAMES}
    rows = []
    for speed in PAPER_SPEEDS:
        pick = speeds == speed
        for name in METRIC_NAMES:
            p, x = (float(metrics[b][name][pick].mean()) for b in BACKENDS)
            rows.append({"speed": speed, "metric": name, "unit": METRIC_UNITS[name],
                         "planar": p, "mjx": x, "difference": x - p})
    return {"benchmark": "mjx_vs_planar", "repetitions": repetitions, "horizon_s": horizon,
            "seed": seed, "seconds_with_compilation": seconds, "rows": rows,
            "device": device_info(), "versions": versions()}


def print_report(report: dict) -> None:
    print(f"Experiment A, {report['repetitions']} repetitions per speed, "
          f"{report['horizon_s']} s; mean per speed: planar / mjx (mjx - planar)")
    names = list(dict.fromkeys(r["metric"] for r in report["rows"]))
    width = max(len(n) for n in names) + 6
    print(f"{'metric [unit]':<{width}}" + "".join(f"{s:>30}" for s in PAPER_SPEEDS))
    for name in names:
        cells = [r for r in report["rows"] if r["metric"] == name]
        label = f"{name} [{cells[0]['unit']}]"
        print(f"{label:<{width}}" + "".join(
            f"{c['planar']:>10.3f} / {c['mjx']:<8.3f}({c['difference']:+.3f})" for c in cells))


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repetitions", type=int, default=5)
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path,
                    default=Path(__file__).parent / "results" / "mjx_vs_planar_cpu.json")
    args = ap.parse_args(argv)
    if args.repetitions < 1 or args.horizon <= 0:
        ap.error("--repetitions must be at least 1 and --horizon positive")
    report = run(args.repetitions, args.horizon, args.seed)
    print_report(report)
    write_json(args.json, report)
    return report


if __name__ == "__main__":
    main()
