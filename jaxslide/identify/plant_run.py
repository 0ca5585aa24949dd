"""``jaxslide calibrate plant``: the multi-start, latency-grid fit of :mod:`.plant`, its
checkpoint, its identifiability analysis and its outputs.

For every latency of the grid (``SimConfig.latency_steps``, static: one compilation each),
every transient definition and every start (the hand-set plant, then scrambled Sobol points
in the unit coordinates), Adam (:func:`jaxslide.tune.optimizers.adam`) moves z for ``steps``
steps; the best point seen is the fit's result. Both definitions share one compiled loss
(a traced one-hot picks the definition). The checkpoint (``DIR/checkpoint.npz``, written
every ``checkpoint_every`` steps and after each fit, atomically) holds the running fit's
Adam state and, in its meta, every finished fit: ``--resume`` continues from it, Ctrl-C ends
the run with one line (:mod:`jaxslide.interrupt`) and the checkpoint intact.

At the best fit of each definition: the exact (hard-threshold) statistics, the float64
forward-mode Jacobian of the normalised residuals with respect to the unit coordinates, its
singular values and vectors and the Laplace/Fisher std (:func:`.plant.identifiability`).

Outputs in DIR: ``plant.json`` (the primary definition's identified PlantParams fields, via
:func:`jaxslide.model.plant_file.write_plant`; the pedestrian factors and the latency in its
``meta``), ``plant_<definition>.json`` for each definition, ``fit.json``, ``fit.png`` and
``residuals.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxslide.checkpoint import load_checkpoint, save_checkpoint
from jaxslide.config.calibrate_plant import (CalibratePlantConfig, config_to_dict,
                                             load_calibrate_plant_config)
from jaxslide.experiments.paper_speeds import PAPER_SPEEDS, paper_speed_scenarios
from jaxslide.identify import plant as ip
from jaxslide.model.plant_file import write_plant
from jaxslide.simulate import SimConfig, SimParams
from jaxslide.tune.optimizers import adam
from jaxslide.tune.sensitivity.jacobian import as_float64

CHECKPOINT = "checkpoint.npz"


def paper_params() -> SimParams:
    """The paper's gains (the defaults) with the controller in smooth mode."""
    p = SimParams()
    return p.replace(controller=p.controller.replace(mode="smooth"))


def problem_for(cfg: CalibratePlantConfig, latency: int) -> ip.Problem:
    sim = SimConfig(horizon=cfg.horizon, substeps=cfg.substeps, latency_steps=latency,
                    estimator=cfg.estimator, record=True, remat=True)
    design = ip.Design(cfg.repetitions, cfg.targets.low_speeds, cfg.targets.recovery_speeds)
    return ip.Problem(tuple(cfg.parameters), design, sim, cfg.statistics)


def targets_for(cfg: CalibratePlantConfig) -> ip.Targets:
    t = cfg.targets
    return ip.paper_targets(t.std_samples, t.peak_fraction, t.peak_sigma, t.recovery_time)


def start_units(cfg: CalibratePlantConfig) -> np.ndarray:
    """(starts, P) unit coordinates of the starts."""
    p = len(cfg.parameters)
    sobol = ip.sobol_units(max(cfg.starts, 1), p, cfg.seed)
    if not cfg.nominal_start:
        return sobol[:cfg.starts]
    return np.concatenate([ip.nominal_units(cfg.parameters)[None], sobol[:cfg.starts - 1]])


def fit_one(vg, z0, weight, cfg: CalibratePlantConfig, state=None, history=None, best=None,
            on_step=None):
    """Adam from z0 (or from ``state``) to ``cfg.steps``; returns (best z, best loss,
    history). ``on_step(state, history, best)`` after each step (the checkpoint)."""
    opt = adam(lambda z, w: vg(z, w), cfg.learning_rate, cfg.gradient_clip, ip.Z_RANGE)
    state = opt.init(jnp.asarray(z0)) if state is None else state
    history = list(history or [])
    best = best or (None, float("inf"))
    while len(history) < cfg.steps:
        z_before = np.asarray(state.z)
        state, value = opt.step(state, weight)
        value = float(value)
        history.append(value)
        if value < best[1]:
            best = (z_before.tolist(), value)
        if on_step is not None:
            on_step(state, history, best)
    final = float(vg(state.z, weight)[0])
    if final < best[1]:
        best = (np.asarray(state.z).tolist(), final)
    return best, history


def run(cfg: CalibratePlantConfig, out_dir: Path, resume: bool = False, log=print) -> dict:
    """The whole calibration; writes DIR's files and returns the fit.json document."""
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = out_dir / CHECKPOINT
    cfg_dict = config_to_dict(cfg)
    params = paper_params()
    scenarios = paper_speed_scenarios(cfg.repetitions, cfg.seed)
    targets = targets_for(cfg)
    starts = start_units(cfg)
    names = tuple(cfg.parameters)
    done, current, restored = [], None, None
    if resume:
        if not ckpt_path.is_file():
            raise ValueError(f"--resume: no checkpoint {ckpt_path}")
        template = adam(None, cfg.learning_rate, cfg.gradient_clip, ip.Z_RANGE).init(
            jnp.zeros(len(names)))
        restored, meta = load_checkpoint(ckpt_path, template)
        if meta.get("config") != cfg_dict:
            raise ValueError(f"--resume: {ckpt_path} was written with another config")
        done, current = meta["done"], meta.get("current")
    t0 = time.perf_counter()
    for latency in cfg.latencies:
        problem = problem_for(cfg, latency)
        vg = jax.jit(jax.value_and_grad(
            lambda z, w, problem=problem: ip.loss(problem, z, params, scenarios, targets, w)))
        for definition in cfg.definitions:
            weight = jnp.asarray([float(d == definition) for d in ip.DEFINITIONS])
            for k in range(cfg.starts):
                key = {"latency": latency, "definition": definition, "start": k}
                if any(all(f[n] == key[n] for n in key) for f in done):
                    continue
                state = history = best = None
                if current is not None and all(current[n] == key[n] for n in key):
                    state, history = restored, current["history"]
                    best = (current["best_z"], current["best_loss"])

                def on_step(state, history, best, key=key):
                    if len(history) % cfg.checkpoint_every == 0:
                        cur = dict(key, history=history, best_z=best[0], best_loss=best[1])
                        save_checkpoint(ckpt_path, state, {"config": cfg_dict, "done": done,
                                                           "current": cur})

                z0 = ip.unit_to_z(starts[k])
                (z, value), history = fit_one(vg, z0, weight, cfg, state, history, best,
                                              on_step)
                u = np.asarray(ip.z_to_unit(jnp.asarray(z)), float)
                done.append(dict(key, u0=starts[k].tolist(), u=u.tolist(), loss=value,
                                 history=history,
                                 values={n: float(ip.unit_to_value(ip.PARAMETERS[n], u[i]))
                                         for i, n in enumerate(names)}))
                # No running fit: the tree is a placeholder of the template's structure.
                save_checkpoint(ckpt_path, adam(None, 1.0, 1.0, ip.Z_RANGE).init(
                    jnp.asarray(z)), {"config": cfg_dict, "done": done, "current": None})
                log(f"latency {latency} {definition:<6} start {k}: loss {history[0]:.2f} → "
                    f"{value:.2f}  ({time.perf_counter() - t0:.0f} s)")
    doc = analyse(cfg, done, params, scenarios, targets, log)
    doc["config"] = cfg_dict
    doc["fit_seconds"] = time.perf_counter() - t0
    write_outputs(cfg, doc, out_dir)
    return doc


def _agreement(fits, names) -> dict:
    """How the starts of one (latency, definition) agree: the losses, and per parameter the
    spread (max − min) of u over the starts within 1 (Δχ²) of the best loss."""
    losses = np.array([f["loss"] for f in fits])
    u = np.array([f["u"] for f in fits])
    near = losses <= losses.min() + 1.0
    spread = u[near].max(0) - u[near].min(0)
    return {"losses": losses.tolist(), "starts_near_best": int(near.sum()),
            "u_spread_near_best": dict(zip(names, spread.tolist())),
            "agree": bool(near.sum() > 1 and spread.max() < 0.1)}


def analyse(cfg, done, params, scenarios, targets, log=print) -> dict:
    """Best fit per definition, residual per latency, start agreement, exact statistics at
    the fit and at the hand-set plant, the Jacobian and identifiability."""
    names = tuple(cfg.parameters)
    doc = {"parameters": {n: dataclasses.asdict(ip.PARAMETERS[n]) for n in names},
           "targets": {"names": list(ip.target_names()),
                       **{k: np.asarray(v).tolist()
                          for k, v in dataclasses.asdict(targets).items()}},
           "fits": done, "definitions": {}}
    rnames = ip.target_names()
    for d in cfg.definitions:
        fits = [f for f in done if f["definition"] == d]
        per_latency = {}
        for lat in cfg.latencies:
            fl = [f for f in fits if f["latency"] == lat]
            per_latency[str(lat)] = {"best_loss": min(f["loss"] for f in fl),
                                     "starts": _agreement(fl, names)}
        best = min(fits, key=lambda f: f["loss"])
        problem = problem_for(cfg, best["latency"])
        u = np.asarray(best["u"])
        r = np.asarray(ip.residuals(problem, jnp.asarray(u), params, scenarios, targets))
        k = ip.DEFINITIONS.index(d)
        with jax.enable_x64(True):
            jac = jax.jit(lambda v, p, s, t: ip.jacobian(problem, v, p, s, t, d))(
                jnp.asarray(u, jnp.float64), as_float64(params), as_float64(scenarios),
                as_float64(targets))
            jac = np.asarray(jac)
        ident = ip.identifiability(jac, u, names)
        exact = ip.exact_report(problem, u, params, scenarios)
        # the exact residuals: the same formula on the hard statistics
        ex = {key: jnp.asarray(v) for key, v in exact[d].items() if key != "transient_std"}
        exact_r = np.asarray(ip.residuals_from_pooled(ex, targets))
        doc["definitions"][d] = {
            "best": {n: best[n] for n in ("latency", "start", "loss", "u", "values")},
            "per_latency": per_latency,
            "residuals_soft": dict(zip(rnames, r[k].tolist())),
            "residuals_exact": dict(zip(rnames, exact_r.tolist())),
            "loss_exact": float(np.sum(exact_r ** 2)),
            "exact": exact, "jacobian": jac.tolist(), "identifiability": ident}
        log(f"{d}: best loss {best['loss']:.2f} at latency {best['latency']} "
            f"(exact {float(np.sum(exact_r ** 2)):.2f}); active bounds: "
            f"{[n for n, p in ident['parameters'].items() if p['active_bound']]}")
    # the hand-set plant at the project's default latency, for comparison
    base = problem_for(cfg, SimConfig().latency_steps)
    u0 = ip.nominal_units(names)
    base_exact = ip.exact_report(base, u0, params, scenarios)
    doc["hand_set"] = {"latency": SimConfig().latency_steps, "exact": base_exact}
    for d in cfg.definitions:
        ex = {key: jnp.asarray(v) for key, v in base_exact[d].items() if key != "transient_std"}
        res = np.asarray(ip.residuals_from_pooled(ex, targets))
        doc["hand_set"][d] = {"residuals_exact": dict(zip(rnames, res.tolist())),
                              "loss_exact": float(np.sum(res ** 2))}
    return doc


def plant_tables(values: dict) -> dict:
    """{table: {field: value}} of the identified PlantParams fields."""
    tables: dict = {}
    for name, v in values.items():
        if name not in ip.PEDESTRIAN_ARRAYS:
            table, field = name.split(".")
            tables.setdefault(table, {})[field] = float(v)
    return tables


def write_outputs(cfg, doc, out_dir: Path) -> None:
    for d, res in doc["definitions"].items():
        values = res["best"]["values"]
        meta = {"source": "jaxslide calibrate plant", "definition": d,
                "latency_steps": res["best"]["latency"], "loss": res["best"]["loss"],
                "pedestrian_factors": {n: v for n, v in values.items()
                                       if n in ip.PEDESTRIAN_ARRAYS}}
        tables = plant_tables(values)
        write_plant(out_dir / f"plant_{d}.json", tables, meta)
        if d == cfg.primary:
            write_plant(out_dir / "plant.json", tables, meta)
    (out_dir / "fit.json").write_text(json.dumps(doc, indent=1) + "\n")
    plot_fit(doc, out_dir / "fit.png")
    plot_residuals(doc, out_dir / "residuals.png")


def plot_fit(doc, path: Path) -> Path:
    """Targets (paper, with its ± as error bars) against the fitted plant per speed, under
    each definition (exact statistics), and the hand-set plant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = doc["targets"]
    speeds = np.asarray(PAPER_SPEEDS)
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    panels = [("mean", "sliding force mean [N]"), ("std", "sliding force std [N]"),
              ("transient", "transient time [s]"), ("peak", "peak force [N]")]
    low = [s < PAPER_SPEEDS[-1] for s in PAPER_SPEEDS]
    paper = {"mean": (t["mean"], t["mean_sigma"]), "std": (t["std"], t["std_sigma"]),
             "transient": ([t["transient_low"] if lo else t["transient_high"] for lo in low],
                           [t["transient_low_sigma"] if lo else t["transient_high_sigma"]
                            for lo in low])}
    colors = {"settle": "tab:blue", "return": "tab:green"}
    for ax, (key, label) in zip(axes, panels):
        if key in paper:
            ax.errorbar(speeds, paper[key][0], yerr=paper[key][1], fmt="ko", capsize=3,
                        label="paper")
        else:
            ax.axhline(150.0, color="k", ls="--", lw=0.8, label="150 N")
        for i, (d, res) in enumerate(doc["definitions"].items()):
            ex = res["exact"][d]
            yerr = ex.get("transient_std") if key == "transient" else None
            ax.errorbar(speeds + 0.02 * (i + 1), ex[key], yerr=yerr, fmt="s-",
                        color=colors.get(d), capsize=2, ms=4,
                        label=f"fit, {d} (latency {res['best']['latency']})")
            hs = doc["hand_set"]["exact"][d]
            ax.plot(speeds - 0.02 * (i + 1), hs[key], "x:", color=colors.get(d), ms=5,
                    label=f"hand-set, {d}")
        ax.set_xlabel("speed [m/s]")
        ax.set_title(label, fontsize=9)
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_residuals(doc, path: Path) -> Path:
    """Normalised residual per target [σ], at each definition's fit and the hand-set plant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = doc["targets"]["names"]
    x = np.arange(len(names))
    defs = list(doc["definitions"])
    width = 0.8 / (2 * len(defs))
    fig, ax = plt.subplots(figsize=(11, 3.8))
    for i, d in enumerate(defs):
        fit = [doc["definitions"][d]["residuals_exact"][n] for n in names]
        hand = [doc["hand_set"][d]["residuals_exact"][n] for n in names]
        ax.bar(x + (2 * i) * width - 0.4 + width / 2, fit, width, label=f"fit, {d}")
        ax.bar(x + (2 * i + 1) * width - 0.4 + width / 2, hand, width, alpha=0.5,
               label=f"hand-set, {d}")
    ax.axhline(0.0, color="k", lw=0.6)
    for y in (-1, 1):
        ax.axhline(y, color="k", lw=0.4, ls=":")
    ax.set_xticks(x, names, rotation=40, ha="right", fontsize=8)
    ax.set_ylabel("(sim − paper) / σ")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _calibrate_plant(args) -> int:
    cfg = load_calibrate_plant_config(args.config)
    out = Path(args.out)
    doc = run(cfg, out, resume=args.resume)
    for d, res in doc["definitions"].items():
        print(f"{d}: loss {res['best']['loss']:.2f} (exact {res['loss_exact']:.2f}) at latency "
              f"{res['best']['latency']}: " + ", ".join(
                  f"{n} = {v:.4g}" for n, v in res["best"]["values"].items()))
    print(f"wrote {out / 'plant.json'}, {out / 'fit.json'}, {out / 'fit.png'}, "
          f"{out / 'residuals.png'}")
    return 0


def add_parser(calibrate_subparsers) -> argparse.ArgumentParser:
    """``calibrate plant --config FILE --out DIR [--resume]``."""
    p = calibrate_subparsers.add_parser(
        "plant", help="identify plant parameters from the paper's Experiment A statistics",
        description="Fit servo, contact and pedestrian parameters (and the command latency, "
                    "by a grid) to the paper's Table II, transients and peaks by gradient "
                    "through the simulation; writes DIR/plant.json, fit.json, fit.png, "
                    "residuals.png (issue 15, part 1).")
    p.add_argument("--config", required=True, help="configs/calibrate_plant.toml or similar")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--resume", action="store_true",
                   help="continue from DIR/checkpoint.npz (same config)")
    p.set_defaults(func=_calibrate_plant)
    return p
