"""Central differences of crowd metrics against the forward-mode derivative at several step
sizes, for one planner parameter and one scenario: does the difference converge to the
derivative as the step shrinks (the derivative is right, the metric rough at larger steps)?

    python benchmarks/fd_steps.py --scenario 20 [--config configs/crowd_mds.toml]
        [--count 32] [--horizon 12] [--field safety_margin] [--json FILE]

The scenario is index K of the config's scenarios drawn with --count (the sensitivity study's
batch); float64, the controller in smooth mode. README, "Sensitivity studies" (the crowd).
"""

import argparse
import dataclasses
import json
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxslide.config import load_run_config  # noqa: E402
from jaxslide.model.scenarios import generate_scenarios  # noqa: E402
from jaxslide.simulate import simulate  # noqa: E402
from jaxslide.tune.sensitivity import as_float64  # noqa: E402

METRICS = ("progress", "peak_force", "mean_force")
STEPS = (1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "crowd_mds.toml"))
    ap.add_argument("--scenario", type=int, required=True)
    ap.add_argument("--count", type=int, default=32)
    ap.add_argument("--horizon", type=float, default=12.0)
    ap.add_argument("--field", default="safety_margin", help="a planner parameter")
    ap.add_argument("--json", help="write the table here")
    args = ap.parse_args()
    run = load_run_config(args.config)
    if not hasattr(run.params.planner, args.field):
        ap.error(f"--field {args.field}: not a parameter of planner {run.sim.planner!r}")
    if not 0 <= args.scenario < args.count:
        ap.error(f"--scenario {args.scenario}: expected an index in [0, {args.count - 1}]")
    jax.config.update("jax_enable_x64", True)
    scenarios = generate_scenarios(dataclasses.replace(run.scenarios, count=args.count))
    one = as_float64(jax.tree_util.tree_map(lambda x: x[args.scenario:args.scenario + 1],
                                            jax.device_get(scenarios)))
    params = as_float64(run.params.replace(
        controller=run.params.controller.replace(mode="smooth")))
    sim = dataclasses.replace(run.sim, horizon=args.horizon)

    @jax.jit
    def metrics(x):
        p = params.replace(planner=params.planner.replace(**{args.field: x}))
        m = simulate(p, one, sim).metrics
        return jnp.stack([getattr(m, k)[0] for k in METRICS])

    x0 = jnp.float64(getattr(params.planner, args.field))
    derivative = np.asarray(jax.jvp(metrics, (x0,), (jnp.float64(1.0),))[1])
    rows = {"derivative": derivative.tolist()}
    print(f"d/d {args.field} at {float(x0):g}, scenario {args.scenario}: {dict(zip(METRICS, derivative))}")
    for h in STEPS:
        fd = np.asarray((metrics(x0 + h) - metrics(x0 - h)) / (2 * h))
        rows[f"{h:g}"] = fd.tolist()
        print(f"  step {h:g}: " + ", ".join(f"{k} {v:.6g}" for k, v in zip(METRICS, fd)))
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"metrics": METRICS, "field": args.field, "scenario": args.scenario,
             "count": args.count, "horizon": args.horizon, "central_differences": rows,
             "versions": {"python": platform.python_version(), "jax": jax.__version__},
             "device": jax.devices()[0].device_kind}, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
