"""``jaxslide calibrate plant``: the multi-start, latency-grid fit of :mod:`.plant`, its
checkpoint, its identifiability analysis and its outputs.

For every latency of the grid (``SimConfig.latency_steps``, static: one compilation each),
every transient definition and every start (the hand-set plant, then scrambled Sobol points
in the unit coordinates), Adam (:func:`jaxslide.tune.optimizers.adam`) moves z for ``steps``
steps on the soft (smooth-surrogate) loss. Both definitions share one compiled loss (a
traced one-hot picks the definition).

Selection is by the EXACT (hard-threshold) loss, not the soft one the gradient follows: the
surrogate can sit far below the exact loss at a knife edge (the 2026-12-15 CPU fit's first
``settle`` result: soft 4.49, exact 86.8, where the hand-set plant's exact loss is 12.0:
some 1.25 m/s runs hover at F_n + band and stop settling in the hard statistic). Along each
start's path the exact loss of both definitions is evaluated every ``exact_every`` steps, at
the end and at the lowest soft loss (one forward simulation each); per (definition, latency)
the lowest exact loss over every evaluated point (of either definition's paths) is reported,
and per definition the overall lowest is the fit. Where the hand-set plant's exact loss is
lower, the hand-set plant is kept instead (``fallback`` in fit.json and plant.json's meta, a
WARNING line). The checkpoint (``DIR/checkpoint.npz``, written
every ``checkpoint_every`` steps and after each fit, atomically) holds the running fit's
Adam state and, in its meta, every finished fit: ``--resume`` continues from it, Ctrl-C ends
the run with one line (:mod:`jaxslide.interrupt`) and the checkpoint intact.

At the selected point of each definition: the exact (hard-threshold) statistics, the float64
forward-mode Jacobian of the normalised residuals with respect to the unit coordinates, its
singular values and vectors and the Laplace/Fisher std (:func:`.plant.identifiability`).

Outputs in DIR: ``plant.json`` (the primary definition's identified PlantParams fields, the
pedestrian factors as its ``pedestrian`` table and the latency as ``loop.latency_steps``, via
:func:`jaxslide.model.plant_file.write_plant`: ``--plant plant.json`` applies all three),
``plant_<definition>.json`` for each definition, ``fit.json``, ``fit.png`` and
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
            on_step=None, path=None):
    """Adam from z0 (or from ``state``) to ``cfg.steps``; returns (best soft (z, loss),
    history, path): history[i] the soft loss at path[i], path the z before each step and,
    last, the final z (len steps + 1; its soft loss is evaluated here and appended to
    history). ``on_step(state, history, best, path)`` after each step (the checkpoint)."""
    opt = adam(lambda z, w: vg(z, w), cfg.learning_rate, cfg.gradient_clip, ip.Z_RANGE)
    state = opt.init(jnp.asarray(z0)) if state is None else state
    history = list(history or [])
    path = list(path or [])
    best = best or (None, float("inf"))
    while len(history) < cfg.steps:
        z_before = np.asarray(state.z)
        state, value = opt.step(state, weight)
        value = float(value)
        history.append(value)
        path.append(z_before.tolist())
        if value < best[1]:
            best = (z_before.tolist(), value)
        if on_step is not None:
            on_step(state, history, best, path)
    final = float(vg(state.z, weight)[0])
    history.append(final)
    path.append(np.asarray(state.z).tolist())
    if final < best[1]:
        best = (np.asarray(state.z).tolist(), final)
    return best, history, path


def candidate_steps(history, every: int) -> list[int]:
    """Indices of a start's path whose exact loss is evaluated: the start, every ``every``
    steps, the end and the lowest soft loss."""
    last = len(history) - 1
    steps = set(range(0, last + 1, every)) | {last, int(np.argmin(history))}
    return sorted(steps)


def evaluate_candidates(problem, path, history, every, params, scenarios, targets) -> list:
    """The exact loss (both definitions) at :func:`candidate_steps` of one start's path."""
    out = []
    for i in candidate_steps(history, every):
        u = np.asarray(ip.z_to_unit(jnp.asarray(path[i])), float)
        losses, _ = ip.exact_losses(problem, u, params, scenarios, targets)
        out.append({"step": i, "u": u.tolist(), "soft_loss": float(history[i]),
                    "exact_loss": losses})
    return out


def values_of(names, u) -> dict:
    return {n: float(ip.unit_to_value(ip.PARAMETERS[n], u[i])) for i, n in enumerate(names)}


#: Jitted once per process for every Problem (static): a resumed or repeated run in the same
#: process reuses the compilations.
_VALUE_AND_GRAD = jax.jit(jax.value_and_grad(ip.loss, argnums=1), static_argnums=0)
_JACOBIAN = jax.jit(ip.jacobian, static_argnames=("problem", "definition"))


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
        def vg(z, w, problem=problem):
            return _VALUE_AND_GRAD(problem, z, params, scenarios, targets, w)
        for definition in cfg.definitions:
            weight = jnp.asarray([float(d == definition) for d in ip.DEFINITIONS])
            for k in range(cfg.starts):
                key = {"latency": latency, "definition": definition, "start": k}
                if any(all(f[n] == key[n] for n in key) for f in done):
                    continue
                state = history = best = path = None
                if current is not None and all(current[n] == key[n] for n in key):
                    state, history, path = restored, current["history"], current["path"]
                    best = (current["best_z"], current["best_loss"])

                def on_step(state, history, best, path, key=key):
                    if len(history) % cfg.checkpoint_every == 0:
                        cur = dict(key, history=history, path=path, best_z=best[0],
                                   best_loss=best[1])
                        save_checkpoint(ckpt_path, state, {"config": cfg_dict, "done": done,
                                                           "current": cur})

                z0 = ip.unit_to_z(starts[k])
                _, history, path = fit_one(vg, z0, weight, cfg, state, history, best,
                                           on_step, path)
                cands = evaluate_candidates(problem, path, history, cfg.exact_every, params,
                                            scenarios, targets)
                by_exact = min(cands, key=lambda c: c["exact_loss"][definition])
                by_soft = min(cands, key=lambda c: c["soft_loss"])
                done.append(dict(key, u0=starts[k].tolist(), history=history,
                                 candidates=cands, end=cands[-1], best_soft=by_soft,
                                 best_exact=by_exact, u=by_exact["u"],
                                 values=values_of(names, by_exact["u"])))
                z = path[-1]
                # No running fit: the tree is a placeholder of the template's structure.
                save_checkpoint(ckpt_path, adam(None, 1.0, 1.0, ip.Z_RANGE).init(
                    jnp.asarray(z)), {"config": cfg_dict, "done": done, "current": None})
                e = cands[-1]
                log(f"latency {latency} {definition:<6} start {k}: soft {history[0]:.2f} → "
                    f"{e['soft_loss']:.2f} (exact {e['exact_loss'][definition]:.2f}); best "
                    f"exact {by_exact['exact_loss'][definition]:.2f} at step "
                    f"{by_exact['step']}  ({time.perf_counter() - t0:.0f} s)")
    doc = analyse(cfg, done, params, scenarios, targets, log)
    doc["config"] = cfg_dict
    doc["fit_seconds"] = time.perf_counter() - t0
    write_outputs(cfg, doc, out_dir)
    return doc


def _agreement(fits, definition, names) -> dict:
    """How the starts of one (latency, definition) agree: each start's best exact loss along
    its path, and per parameter the spread (max − min) of u over the starts within 1 (Δχ²)
    of the best."""
    losses = np.array([f["best_exact"]["exact_loss"][definition] for f in fits])
    u = np.array([f["best_exact"]["u"] for f in fits])
    near = losses <= losses.min() + 1.0
    spread = u[near].max(0) - u[near].min(0)
    return {"exact_losses": losses.tolist(),
            "end_soft_losses": [f["end"]["soft_loss"] for f in fits],
            "end_exact_losses": [f["end"]["exact_loss"][definition] for f in fits],
            "starts_near_best": int(near.sum()),
            "u_spread_near_best": dict(zip(names, spread.tolist())),
            "agree": bool(near.sum() > 1 and spread.max() < 0.1)}


def _candidates(done, latency=None) -> list:
    """Every evaluated point (of either definition's paths), tagged with its origin."""
    return [dict(c, latency=f["latency"], path_definition=f["definition"], start=f["start"])
            for f in done if latency is None or f["latency"] == latency
            for c in f["candidates"]]


def starts_table(done) -> list:
    """Per start: soft and exact loss at its end, at its lowest soft loss, and its best exact
    point along the path (both definitions' exact losses)."""
    return [{"latency": f["latency"], "definition": f["definition"], "start": f["start"],
             **{k: {"step": f[k]["step"], "soft_loss": f[k]["soft_loss"],
                    "exact_loss": f[k]["exact_loss"]}
                for k in ("end", "best_soft", "best_exact")}} for f in done]


def analyse(cfg, done, params, scenarios, targets, log=print) -> dict:
    """Per definition the point of lowest EXACT loss (over every start's evaluated path points
    at every latency; the hand-set plant instead where it is better: ``fallback``), the
    residuals per latency, the starts' agreement, the exact statistics and peak distribution
    at that point and at the hand-set plant, the Jacobian and identifiability there."""
    names = tuple(cfg.parameters)
    r = cfg.repetitions
    doc = {"parameters": {n: dataclasses.asdict(ip.PARAMETERS[n]) for n in names},
           "targets": {"names": list(ip.target_names()),
                       **{k: np.asarray(v).tolist()
                          for k, v in dataclasses.asdict(targets).items()}},
           "selection": "lowest exact (hard-threshold) loss over every start's path, "
                        f"evaluated every {cfg.exact_every} steps, at its end and at its "
                        "lowest soft loss; the hand-set plant where that is lower",
           "fits": done, "starts": starts_table(done), "definitions": {}}
    rnames = ip.target_names()
    # the hand-set plant at the project's default latency: the reference and the fallback
    hand_latency = SimConfig().latency_steps
    base = problem_for(cfg, hand_latency)
    u_hand = ip.nominal_units(names)
    hand_losses, base_exact = ip.exact_losses(base, u_hand, params, scenarios, targets)
    hand_res = ip.exact_residuals(base_exact, targets)
    doc["hand_set"] = {"latency": hand_latency, "u": u_hand.tolist(),
                       "values": values_of(names, u_hand), "exact": base_exact,
                       "peaks": ip.peak_summary(base_exact["runs"]["peak"], r)}
    for d in cfg.definitions:
        doc["hand_set"][d] = {"residuals_exact": dict(zip(rnames, hand_res[d].tolist())),
                              "loss_exact": hand_losses[d]}
    for d in cfg.definitions:
        per_latency = {}
        for lat in cfg.latencies:
            sel = ip.select_best(_candidates(done, lat), d)["candidate"]
            fl = [f for f in done if f["latency"] == lat and f["definition"] == d]
            per_latency[str(lat)] = {
                "best_exact_loss": sel["exact_loss"][d], "soft_loss_there": sel["soft_loss"],
                "from": {"definition": sel["path_definition"], "start": sel["start"],
                         "step": sel["step"]},
                "starts": _agreement(fl, d, names) if fl else None}
        choice = ip.select_best(_candidates(done), d, hand_losses[d])
        if choice["fallback"]:
            latency, u = hand_latency, u_hand
            origin = {"hand_set": True}
            log(f"WARNING: {d}: {choice['reason']}: plant_{d}.json keeps the HAND-SET plant")
        else:
            c = choice["candidate"]
            latency, u = c["latency"], np.asarray(c["u"])
            origin = {"definition": c["path_definition"], "start": c["start"],
                      "step": c["step"]}
        problem = problem_for(cfg, latency)
        k = ip.DEFINITIONS.index(d)
        soft_r = np.asarray(ip.residuals(problem, jnp.asarray(u), params, scenarios,
                                         targets))[k]
        with jax.enable_x64(True):
            jac = np.asarray(_JACOBIAN(problem, jnp.asarray(u, jnp.float64),
                                       as_float64(params), as_float64(scenarios),
                                       as_float64(targets), definition=d))
        ident = ip.identifiability(jac, u, names)
        exact = ip.exact_report(problem, u, params, scenarios)
        exact_r = ip.exact_residuals(exact, targets)[d]
        doc["definitions"][d] = {
            "best": {"latency": latency, "u": u.tolist(), "values": values_of(names, u),
                     "from": origin, "loss_exact": float(np.sum(exact_r ** 2)),
                     "loss_soft": float(np.sum(soft_r ** 2))},
            "fallback": bool(choice["fallback"]), "fallback_reason": choice["reason"],
            "hand_set_loss_exact": hand_losses[d],
            "per_latency": per_latency,
            "residuals_soft": dict(zip(rnames, soft_r.tolist())),
            "residuals_exact": dict(zip(rnames, exact_r.tolist())),
            "loss_exact": float(np.sum(exact_r ** 2)),
            "peaks": ip.peak_summary(exact["runs"]["peak"], r),
            "exact": exact, "jacobian": jac.tolist(), "identifiability": ident}
        log(f"{d}: exact loss {float(np.sum(exact_r ** 2)):.2f} (soft "
            f"{float(np.sum(soft_r ** 2)):.2f}) at latency {latency}, from {origin}; hand-set "
            f"exact {hand_losses[d]:.2f}; active bounds: "
            f"{[n for n, p in ident['parameters'].items() if p['active_bound']]}")
    return doc


def plant_tables(values: dict, latency: int) -> dict:
    """{table: {field: value}} of the identified PlantParams fields, the pedestrian factors
    (1.0 where not identified: the file then states the whole pedestrian table) and
    ``loop.latency_steps``."""
    tables: dict = {"pedestrian": {field: 1.0 for field in ip.PEDESTRIAN_FIELDS.values()}}
    for name, v in values.items():
        if name in ip.PEDESTRIAN_FIELDS:
            tables["pedestrian"][ip.PEDESTRIAN_FIELDS[name]] = float(v)
        else:
            table, field = name.split(".")
            tables.setdefault(table, {})[field] = float(v)
    tables["loop"] = {"latency_steps": int(latency)}
    return tables


def write_outputs(cfg, doc, out_dir: Path) -> None:
    for d, res in doc["definitions"].items():
        values = res["best"]["values"]
        meta = {"source": "jaxslide calibrate plant", "definition": d,
                "identified": list(values),
                "loss_exact": res["loss_exact"], "loss_soft": res["best"]["loss_soft"],
                "hand_set_loss_exact": res["hand_set_loss_exact"],
                "fallback": res["fallback"], "fallback_reason": res["fallback_reason"],
                "from": res["best"]["from"]}
        tables = plant_tables(values, res["best"]["latency"])
        write_plant(out_dir / f"plant_{d}.json", tables, meta)
        if d == cfg.primary:
            write_plant(out_dir / "plant.json", tables, meta)
    (out_dir / "fit.json").write_text(json.dumps(doc, indent=1) + "\n")
    plot_fit(doc, out_dir / "fit.png")
    plot_residuals(doc, out_dir / "residuals.png")


def peak_lines(doc) -> list[str]:
    """The printed peak distribution per speed: fitted (each definition) and hand-set."""
    def fmt(peaks):
        return "  ".join(f"{s}: {p['median']:.0f} ({p['min']:.0f}-{p['max']:.0f})"
                         for s, p in peaks.items())
    head = ("peak arc force [N], median (min-max) per speed [m/s]; the paper: over 150 N in "
            "most cases, no upper figure")
    lines = [head]
    for d, res in doc["definitions"].items():
        lines.append(f"  fit {d:<6}  {fmt(res['peaks'])}")
    lines.append(f"  hand-set    {fmt(doc['hand_set']['peaks'])}")
    return lines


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
        print(f"{d}: exact loss {res['loss_exact']:.2f} (soft {res['best']['loss_soft']:.2f}; "
              f"hand-set exact {res['hand_set_loss_exact']:.2f}) at latency "
              f"{res['best']['latency']}: " + ", ".join(
                  f"{n} = {v:.4g}" for n, v in res["best"]["values"].items()))
        if res["fallback"]:
            print(f"WARNING: {d}: {res['fallback_reason']}: plant_{d}.json"
                  f"{' and plant.json' if d == cfg.primary else ''} hold the HAND-SET plant")
    for line in peak_lines(doc):
        print(line)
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
