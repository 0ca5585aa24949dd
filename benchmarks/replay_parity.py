"""Replay parity of the robot runtime against the simulator, in float64 and float32 (JSON).

Records closed-loop ``simulate(..., record=True)`` runs (every behaviour) with the ``ideal``
and ``lstm`` estimators, replays the recorded sensor readings and nominal commands through
``jaxslide_runtime.runtime.Runtime`` and prints the step-by-step command differences: against
a float64 simulation (the test's 1e-9 bound, ``tests/deploy/test_replay_parity.py``) and
against the float32 simulation that tuning runs.

    python benchmarks/replay_parity.py [--count 24] [--horizon 2.5] [--json FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from jaxslide import replay  # noqa: E402
from jaxslide.model.scenarios import ScenarioConfig, generate_scenarios  # noqa: E402
from jaxslide.simulate import SimConfig, SimParams  # noqa: E402
from tests.deploy.test_replay_parity import lstm_weights  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--count", type=int, default=24, help="scenarios (default 24)")
    parser.add_argument("--horizon", type=float, default=2.5, help="seconds (default 2.5)")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    if args.count < 1 or not 0.01 <= args.horizon <= 600:
        parser.error("--count must be ≥ 1 and --horizon in [0.01, 600] s")
    scenarios = generate_scenarios(ScenarioConfig(count=args.count, seed=args.seed,
                                                  behaviour_weights=(1.0, 1.0, 1.0)))
    rows = []
    for estimator in ("ideal", "lstm"):
        params = SimParams()
        if estimator == "lstm":
            params = dataclasses.replace(params, estimator=lstm_weights())
        config = SimConfig(horizon=args.horizon, estimator=estimator)
        for precision in ("float64", "float32"):
            with jax.enable_x64(precision == "float64"):
                dtype = np.dtype(precision)
                s = jax.tree_util.tree_map(
                    lambda x: np.asarray(x, dtype)
                    if np.issubdtype(np.asarray(x).dtype, np.floating) else x, scenarios)
                trajectory = replay.record(params, s, config)
            bundle = replay.runtime_bundle(params, estimator)
            replayed = replay.replay(bundle, trajectory, replay.sensor_offsets(params, s),
                                     "raw" if estimator == "lstm" else "estimated")
            row = {"estimator": estimator, "simulation": precision,
                   **replay.compare(trajectory, replayed)}
            rows.append(row)
            print(json.dumps(row))
    result = {"rows": rows, "scenarios": args.count, "horizon_s": args.horizon,
              "seed": args.seed, "machine": platform.platform(), "python": platform.python_version(),
              "jax": jax.__version__, "numpy": np.__version__}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
