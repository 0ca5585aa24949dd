"""How well the tuner's gradient estimate points downhill, at chosen gains.

For each point (M, λ_n, F_n, ξ_max) of the tuned gains: the per-scenario Jacobian J (N, G) of
the training costs in forward mode (smooth mode, as :func:`jaxslide.tune.gradient.clipped_gradient`
computes it) on ``--count`` scenarios, the quantiles of its row norms, and the central secant
of the exact objective (the one the robot runs and the held-out set scores) over ±``--delta``
in z on the same scenarios. Then, for the plain mean and for each clip quantile, the cosine
between that secant and the batch gradient of each of ``--batches`` equal slices of the
scenarios (what one optimiser step sees) and of all of them. The clip is the tuner's: each
scenario's row clipped to the quantile of the batch's row norms, then the mean (the mean
objective; ``tests/test_bench_smoke.py`` checks it against ``clipped_gradient``).

    python benchmarks/gradient_quality.py --json benchmarks/results/gradient_quality_cpu.json
    python benchmarks/gradient_quality.py --count 8 --batches 2 --horizon 0.5 --points 2,0.5,45,0.5

With ``--values-only`` it only scores the objective at each point (exact and smooth mode), e.g.
on the tuner's held-out set (``--stream 2147483647 --count 2048``); the points are taken
exactly, not BOUND_MARGIN inside the ranges as the tuner's start is.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from bench_sim import device_info, versions, write_json  # noqa: E402
from jaxslide.config import load_tune_config  # noqa: E402
from jaxslide.tune import gains as gain_map  # noqa: E402
from jaxslide.tune.objective import (eval_sim, evaluation_params, make_objective,  # noqa: E402
                                     training_params)
from jaxslide.tune.streams import HELD_OUT_STREAM, scenario_stream  # noqa: E402

#: The points of the README's table: the paper's gains, on the way, near the optimum.
DEFAULT_POINTS = ("2,0.5,45,0.5", "0.6,0.5,22,0.9", "0.3,0.5,21,0.97")
#: Seed stream of the scenarios (apart from the tuner's minibatches and held-out set).
STREAM = 777


def clip_mean(jac, quantile: float):
    """Mean of the rows of ``jac`` (N, G), each clipped to the ``quantile`` of the row
    norms (1: the plain mean) — the tuner's clipped gradient for the mean objective."""
    norm = np.linalg.norm(jac, axis=1)
    limit = np.quantile(norm, quantile)
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-30), 1.0)
    return (jac * scale[:, None]).mean(axis=0)


def cosine(a, b) -> float:
    return float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))


def measure(config, point, count: int, batches: int, delta: float, quantiles,
            stream: int = STREAM, values_only: bool = False) -> dict:
    names = config.settings.gains
    base = config.run.params.controller.sliding.replace(**dict(zip(names, point)))
    z = jnp.asarray(gain_map.to_unconstrained(base, names, margin=0.0))  # the point exactly
    scenarios = scenario_stream(config, stream, count)
    sim = eval_sim(config)
    train = make_objective(config, training_params(config), sim)
    exact = jax.jit(lambda z, sc: make_objective(config, evaluation_params(config), sim)(z, sc)[0])
    smooth = jax.jit(lambda z, sc: train(z, sc)[0])
    values = {"objective_exact": float(exact(z, scenarios)),
              "objective_smooth": float(smooth(z, scenarios))}
    if values_only:
        return {"gains": dict(zip(names, map(float, point))), **values}

    @jax.jit
    def jacobian(z, sc):
        tangent = lambda v: jax.jvp(lambda z: train(z, sc)[1][0], (z,), (v,))[1]  # noqa: E731
        return jax.vmap(tangent, out_axes=1)(jnp.eye(z.shape[0], dtype=z.dtype))

    t0 = time.perf_counter()
    jac = np.asarray(jacobian(z, scenarios), float)
    secants = {}
    for mode, f in (("exact", exact), ("smooth", smooth)):
        steps = np.eye(len(names)) * delta
        secants[mode] = np.array([(float(f(z + e, scenarios)) - float(f(z - e, scenarios)))
                                  / (2 * delta) for e in steps])
    norm = np.linalg.norm(jac, axis=1)
    size = count // batches
    rows = {}
    for q in quantiles:
        label = "plain mean" if q >= 1.0 else f"clip {q:g}"
        per_batch = [cosine(clip_mean(jac[k * size:(k + 1) * size], q), secants["exact"])
                     for k in range(batches)]
        g = clip_mean(jac, q)
        rows[label] = {"quantile": q, "gradient": g.tolist(),
                       "cosine_exact": cosine(g, secants["exact"]),
                       "cosine_smooth": cosine(g, secants["smooth"]),
                       "batch_cosines_exact": per_batch}
    return {"gains": dict(zip(names, map(float, point))), **values, "z": np.asarray(z).tolist(),
            "norm_quantiles": dict(zip(("50", "90", "99", "max"),
                                       np.quantile(norm, [0.5, 0.9, 0.99, 1.0]).tolist())),
            "secant_exact": secants["exact"].tolist(),
            "secant_smooth": secants["smooth"].tolist(),
            "estimates": rows, "seconds": time.perf_counter() - t0}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "tune.toml"))
    parser.add_argument("--points", nargs="+", default=list(DEFAULT_POINTS),
                        help="gains as comma-separated values of the config's tune.gains")
    parser.add_argument("--count", type=int, default=1024)
    parser.add_argument("--batches", type=int, default=4)
    parser.add_argument("--delta", type=float, default=0.05, help="secant half-step in z")
    parser.add_argument("--quantiles", type=float, nargs="+", default=[1.0, 0.9, 0.5])
    parser.add_argument("--horizon", type=float, help="override the horizon [s]")
    parser.add_argument("--stream", type=int, default=STREAM,
                        help=f"scenario seed stream ({HELD_OUT_STREAM}: the tuner's held-out "
                             f"set, with --count = its eval_count)")
    parser.add_argument("--values-only", action="store_true",
                        help="only the exact and smooth objectives at each point")
    parser.add_argument("--json", help="write the report here")
    args = parser.parse_args(argv)
    config = load_tune_config(args.config)
    if args.horizon:
        config = dataclasses.replace(config, run=dataclasses.replace(
            config.run, sim=dataclasses.replace(config.run.sim, horizon=args.horizon)))
    names = config.settings.gains
    results = []
    for text in args.points:
        point = [float(v) for v in text.split(",")]
        if len(point) != len(names):
            parser.error(f"--points {text}: give {len(names)} values ({', '.join(names)})")
        r = measure(config, point, args.count, args.batches, args.delta, args.quantiles,
                    args.stream, args.values_only)
        results.append(r)
        print(f"gains {text}: objective exact {r['objective_exact']:.4f}, smooth "
              f"{r['objective_smooth']:.4f}", flush=True)
        if args.values_only:
            continue
        q = r["norm_quantiles"]
        print(f"gains {text}: norms median {q['50']:.3g}, 90 % {q['90']:.3g}, "
              f"max {q['max']:.3g} ({r['seconds']:.0f} s)", flush=True)
        for label, e in r["estimates"].items():
            b = e["batch_cosines_exact"]
            print(f"  {label:>10}: cosine with the exact secant {e['cosine_exact']:+.2f} "
                  f"(batches of {args.count // args.batches}: {min(b):+.2f} to {max(b):+.2f})",
                  flush=True)
    report = {"benchmark": "jaxslide.tune gradient quality", "device": device_info(),
              "versions": versions(),
              "config": {"file": args.config, "tuned": list(names), "count": args.count,
                         "batches": args.batches, "delta": args.delta,
                         "horizon": config.run.sim.horizon, "stream": args.stream,
                         "temperature": float(config.run.params.controller.temperature)},
              "points": results}
    if args.json:
        write_json(args.json, report, indent=1)


if __name__ == "__main__":
    main()
