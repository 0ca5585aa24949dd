"""The documented sensor fit (README "Sensor calibration from the published estimator") and
Experiment A with the published estimator in the loop, before and after it, on this CPU.

    JAXSLIDE_REFERENCE=../shared/reference python benchmarks/calibrate_sensor.py \
        [--out results/calibrate_sensor] [--json benchmarks/results/calibrate_sensor_cpu.json]

Runs ``jaxslide calibrate sensor --config configs/calibrate_sensor.toml`` (the full 9 × 4
grid) and ``--config configs/calibrate_sensor_svr.toml`` (the grid matched to the published
SVRs' support vectors), imports the
published network (``jaxslide estimator import-tflite``) and runs ``jaxslide experiment
paper-speeds --controllers sliding_ds --estimators ideal lstm`` on the default plant and
with ``--plant DIR/sensor.json`` and the identified frame's weights ``DIR/estimator.npz``. Skips with a message where the reference file is absent.
"""

import argparse
import json
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from jaxslide import cli
from jaxslide.identify import sensor as S


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default=str(ROOT / "results" / "calibrate_sensor"))
    parser.add_argument("--json", default=str(ROOT / "benchmarks" / "results"
                                              / "calibrate_sensor_cpu.json"))
    parser.add_argument("--config", default=str(ROOT / "configs" / "calibrate_sensor.toml"))
    parser.add_argument("--sector-config",
                        default=str(ROOT / "configs" / "calibrate_sensor_svr.toml"))
    args = parser.parse_args()
    config = S.load_sensor_fit_config(args.config)
    if not config.tflite_path().is_file():
        print(f"skipped: the published estimator {config.tflite_path()} is absent")
        return 0
    out = Path(args.out)
    t0 = time.perf_counter()
    if cli.main(["calibrate", "sensor", "--config", args.config, "--out", str(out / "fit")]):
        return 1
    fit_seconds = time.perf_counter() - t0
    t0 = time.perf_counter()
    if cli.main(["calibrate", "sensor", "--config", args.sector_config, "--out",
                 str(out / "fit_svr")]):
        return 1
    sector_seconds = time.perf_counter() - t0
    weights = out / "published_lstm.npz"
    if cli.main(["estimator", "import-tflite", str(config.tflite_path()), "--out",
                 str(weights)]):
        return 1
    experiments = {}
    # The fitted sensor is read by the network through the identified frame: the published
    # weights with the frame's per-channel signs (fit/estimator.npz) where it is one.
    framed = out / "fit" / "estimator.npz"
    fitted_weights = framed if framed.is_file() else weights
    for name, plant, w in (("default", [], weights),
                           ("fitted", ["--plant", str(out / "fit" / "sensor.json")],
                            fitted_weights)):
        t1 = time.perf_counter()
        if cli.main(["experiment", "paper-speeds", "--controllers", "sliding_ds",
                     "--estimators", "ideal", "lstm", "--estimator-weights", str(w),
                     "--no-plots", "--out", str(out / f"paper_speeds_{name}"), *plant]):
            return 1
        rows = json.loads((out / f"paper_speeds_{name}" / "results.json").read_text())
        experiments[name] = {"seconds": time.perf_counter() - t1, "weights": str(w.name),
                             "rows": rows}
    fit = json.loads((out / "fit" / "fit.json").read_text())
    result = {"benchmark": "calibrate_sensor", "machine": platform.processor() or
              platform.machine(), "command": "jaxslide calibrate sensor --config "
              "configs/calibrate_sensor.toml --out DIR", "fit_seconds": fit_seconds,
              "fit": fit, "sector_command": "jaxslide calibrate sensor --config "
              "configs/calibrate_sensor_svr.toml --out DIR", "sector_fit_seconds": sector_seconds,
              "sector_fit": json.loads((out / "fit_svr" / "fit.json").read_text()),
              "paper_speeds": experiments}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
