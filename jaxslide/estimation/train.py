"""Training of the LSTM estimator (SPEC §8) with optax, and of the SVR baseline.

``jaxslide estimator train --config configs/estimator.toml --out DIR`` runs :func:`train`.
The training config (TOML, read by :mod:`jaxslide.config.train`) has three tables, every
field optional::

    [data]       # where the calibration data comes from (one of):
    calibration = "calibration.toml"   # generate it with this calibration config (default)
    directory = "results/calibration"  # or read train.npz, validation.npz, test_*.npz
    matlab = ["tests.mat"]             # or the paper's MATLAB files (split 9:1 by test)

    [training]   # the LSTM: seed, epochs, batch_size, learning_rate, final_learning_rate,
                 # huber_delta, gradient_clip, steps_per_call, checkpoint_every
    [svr]        # the ν-SVR baseline: max_samples, nu, c, kernel_scale (0 samples: no SVR)

Paths are relative to the config file. The loss is the Huber loss (δ = ``huber_delta``) of
the error in units of each output's training-set standard deviation, summed over
(F_x, F_y, M_z); Adam with a cosine learning-rate decay and global-norm gradient clipping.
The weights kept are those of the epoch with the lowest validation loss.

DIR receives: ``lstm.npz`` (the weights, :mod:`jaxslide.estimation.lstm` format),
``svr_Fx.npz``, ``svr_Fy.npz``, ``svr_Tz.npz`` (the SVR baseline, the published layout),
``data/`` (the calibration data used, :mod:`jaxslide.estimation.dataset` format),
``history.json`` (per-epoch losses), ``config.json`` (the resolved config) and
``checkpoint.npz`` (weights, optimiser state and history after the last finished epoch).
With ``resume`` a run continues from ``checkpoint.npz``; the result is the same as an
uninterrupted run (each epoch's shuffle is drawn from ``fold_in(seed, epoch)``).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from jaxslide.checkpoint import load_checkpoint, save_checkpoint
# load_train_config is imported for jaxslide/cli.py, which reads the config through here.
from jaxslide.config import (CalibrationConfig, EstimatorTrainConfig, SVRConfig,  # noqa: F401
                             TrainingConfig, load_calibration_config, load_train_config)
from jaxslide.estimation import dataset as ds
from jaxslide.estimation import lstm

#: Floor of the per-channel input scale [N, N·m]: channels that hardly move (cross-talk
#: axes in small data sets) are not blown up.
MIN_INPUT_SCALE = 1e-2


# ---------------------------------------------------------------------------------------
# Data


def _split_by_sequence(data: ds.CalibrationData, fraction: float, seed: int):
    """(train, validation) with a seeded ``fraction`` of the sequences in validation."""
    n_seq = len(data.profile)
    rng = np.random.default_rng(seed)
    n_val = max(1, int(round(fraction * n_seq))) if n_seq > 1 else 0
    val = np.zeros(n_seq, bool)
    val[rng.permutation(n_seq)[:n_val]] = True
    return ds.select_sequences(data, ~val), ds.select_sequences(data, val)


def load_training_data(config: EstimatorTrainConfig, out: Path | None = None
                       ) -> dict[str, ds.CalibrationData]:
    """The splits {train, validation, test_*} the config names (generated ones are written
    to ``out/data`` and read back from there on resume)."""
    from jaxslide.estimation import calibration

    if config.source == "calibration":
        cached = out / "data" if out is not None else None
        if cached is not None and (cached / "train.npz").is_file():
            return ds.load_splits(cached)
        cal = (CalibrationConfig() if config.path is None
               else load_calibration_config(config.path))
        splits = calibration.generate_calibration(cal)
        if cached is not None:
            calibration.write_calibration(cached, splits, cal)
        return splits
    if config.source == "directory":
        return ds.load_splits(config.path)
    merged = ds.concatenate([ds.load_matlab(p) for p in config.path])
    train, validation = _split_by_sequence(merged, config.training.validation_fraction,
                                           config.training.seed)
    return {"train": train, "validation": validation}


def window_arrays(data: ds.CalibrationData):
    """(windows (N, 6, 6), targets (N, 3)) as float32."""
    return (np.asarray(ds.windows(data.measured, data.sequence, lstm.WINDOW), np.float32),
            np.asarray(data.applied, np.float32))


# ---------------------------------------------------------------------------------------
# LSTM


def make_optimizer(training: TrainingConfig, total_steps: int):
    schedule = optax.cosine_decay_schedule(
        training.learning_rate, max(total_steps, 1),
        alpha=training.final_learning_rate / training.learning_rate)
    return optax.chain(optax.clip_by_global_norm(training.gradient_clip), optax.adam(schedule))


def huber_loss(weights: lstm.LSTMWeights, windows, targets, delta):
    """Mean over samples of Σ_axes Huber((estimate − applied) / output_scale)."""
    error = (lstm.predict(weights, windows) - targets) / weights.output_scale
    return jnp.mean(jnp.sum(optax.huber_loss(error, delta=delta), -1))


def _train_calls(optimizer, delta):
    @jax.jit
    def run(weights, opt_state, windows, targets, batches):
        """Optimiser steps over ``batches`` (K, B) sample indices; returns the mean loss."""
        def step(carry, index):
            w, s = carry
            loss, grads = jax.value_and_grad(huber_loss)(w, windows[index], targets[index], delta)
            # The scales are fixed by the data, not learned.
            grads = grads.replace(input_scale=jnp.zeros_like(grads.input_scale),
                                  output_scale=jnp.zeros_like(grads.output_scale))
            updates, s = optimizer.update(grads, s, w)
            return (optax.apply_updates(w, updates), s), loss

        (weights, opt_state), losses = jax.lax.scan(step, (weights, opt_state), batches)
        return weights, opt_state, jnp.mean(losses)

    return run


def dataset_loss(weights, windows, targets, delta, chunk=16384) -> float:
    """Mean Huber loss over a whole split, in chunks."""
    fn = jax.jit(lambda w, x, y: huber_loss(w, x, y, delta) * x.shape[0])
    total = 0.0
    for start in range(0, windows.shape[0], chunk):
        total += float(fn(weights, windows[start:start + chunk], targets[start:start + chunk]))
    return total / max(windows.shape[0], 1)


def train_lstm(splits: dict, training: TrainingConfig, out: Path | None = None,
               resume: bool = False, progress: bool = True, config_dict: dict | None = None):
    """Train the LSTM on ``splits['train']``, select on ``splits['validation']``.

    Returns (best weights, history: list of per-epoch dicts).
    """
    windows, targets = window_arrays(splits["train"])
    val_windows, val_targets = window_arrays(splits["validation"])
    n = windows.shape[0]
    batch = min(training.batch_size, n)
    steps_per_epoch = n // batch
    calls = -(-steps_per_epoch // training.steps_per_call)
    total_steps = steps_per_epoch * training.epochs
    optimizer = make_optimizer(training, total_steps)
    run = _train_calls(optimizer, training.huber_delta)

    input_scale = np.maximum(windows[:, -1].std(0), MIN_INPUT_SCALE)
    output_scale = np.maximum(targets.std(0), MIN_INPUT_SCALE)
    key = jax.random.key(training.seed)
    weights = lstm.init_weights(jax.random.fold_in(key, 0), input_scale, output_scale)
    opt_state = optimizer.init(weights)
    best = weights
    history: list[dict] = []
    first_epoch = 0
    checkpoint = out / "checkpoint.npz" if out is not None else None
    if resume and checkpoint is not None and checkpoint.is_file():
        (weights, opt_state, best), meta = load_checkpoint(checkpoint, (weights, opt_state, best))
        if config_dict is not None and meta.get("config") != config_dict:
            raise ValueError(f"{checkpoint}: written by a different config; use a new --out "
                             f"directory or the same config to resume")
        history, first_epoch = meta["history"], meta["epoch"] + 1

    windows_d, targets_d = jnp.asarray(windows), jnp.asarray(targets)
    bar = tqdm(total=training.epochs * calls, initial=first_epoch * calls, disable=not progress,
               unit="call", desc="lstm", dynamic_ncols=True)
    for epoch in range(first_epoch, training.epochs):
        start = time.perf_counter()
        perm = jax.random.permutation(jax.random.fold_in(key, epoch + 1), n)
        order = np.asarray(perm[:steps_per_epoch * batch]).reshape(steps_per_epoch, batch)
        losses = []
        for c in range(calls):
            chunk = jnp.asarray(order[c * training.steps_per_call:(c + 1) * training.steps_per_call])
            weights, opt_state, loss = run(weights, opt_state, windows_d, targets_d, chunk)
            losses.append(float(loss) * chunk.shape[0])
            bar.update(1)
            bar.set_postfix(epoch=epoch + 1, loss=f"{float(loss):.4f}")
        train_loss = sum(losses) / steps_per_epoch
        val_loss = dataset_loss(weights, val_windows, val_targets, training.huber_delta)
        best_so_far = min([h["validation_loss"] for h in history], default=math.inf)
        if val_loss < best_so_far:
            best = weights
        history.append({"epoch": epoch, "train_loss": train_loss, "validation_loss": val_loss,
                        "seconds": time.perf_counter() - start})
        if checkpoint is not None and ((epoch + 1) % training.checkpoint_every == 0
                                       or epoch + 1 == training.epochs):
            save_checkpoint(checkpoint, (weights, opt_state, best),
                            {"epoch": epoch, "history": history, "config": config_dict})
    bar.close()
    return best, history


def train(config: EstimatorTrainConfig, out, resume: bool = False, progress: bool = True):
    """The whole job: data, LSTM, SVR baseline; returns a summary dict (also printed by the
    CLI). See the module docstring for what ``out`` receives."""
    from jaxslide.estimation import svr

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config_dict = config.to_dict()
    config_file = out / "config.json"
    if resume and config_file.is_file() and json.loads(config_file.read_text()) != config_dict:
        raise ValueError(f"{config_file}: the run in {out} used a different config; use a new "
                         f"--out directory or the same config to resume")
    config_file.write_text(json.dumps(config_dict, indent=2) + "\n")
    start = time.perf_counter()
    splits = load_training_data(config, out)
    for name in ("train", "validation"):
        if name not in splits or splits[name].measured.shape[0] == 0:
            raise ValueError(f"the training data has no {name!r} samples")
    best, history = train_lstm(splits, config.training, out, resume, progress, config_dict)
    source = f"trained by jaxslide estimator train (seed {config.training.seed})"
    lstm.save_weights(out / "lstm.npz", best, source=source)
    (out / "history.json").write_text(json.dumps(history, indent=1) + "\n")
    summary = {"samples": {k: int(v.measured.shape[0]) for k, v in splits.items()},
               "epochs": len(history),
               "best_validation_loss": min(h["validation_loss"] for h in history),
               "lstm_seconds": time.perf_counter() - start}
    if config.svr.max_samples > 0:
        t0 = time.perf_counter()
        model, chosen = fit_svr_baseline(splits["train"], splits["validation"], config.svr,
                                         config.training.seed)
        svr.save_svr(out / "svr", model)
        summary["svr_seconds"] = time.perf_counter() - t0
        summary["svr_kernel_scales"] = chosen
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def fit_svr_baseline(train_data: ds.CalibrationData, validation: ds.CalibrationData,
                     config: SVRConfig, seed: int):
    """The paper's ν-SVR per output on the current sample, κ chosen on validation data.

    Returns (SVREstimator, {output: chosen κ}).
    """
    from jaxslide.estimation import svr

    rng = np.random.default_rng(seed)
    n, n_val = train_data.measured.shape[0], validation.measured.shape[0]
    keep = np.sort(rng.choice(n, min(n, config.max_samples), replace=False))
    check = np.sort(rng.choice(n_val, min(n_val, config.validation_samples), replace=False))
    inputs = np.asarray(train_data.measured, np.float64)[keep][:, list(svr.SVR_INPUTS)]
    targets = np.asarray(train_data.applied, np.float64)[keep]
    val_raw = jnp.asarray(np.asarray(validation.measured)[check][:, list(svr.SVR_INPUTS)])
    val_targets = np.asarray(validation.applied)[check]
    predict = jax.jit(svr.svr_predict)
    models, chosen = {}, {}
    for j, name in enumerate(svr.OUTPUTS):
        best = None
        for scale in config.kernel_scales:
            model = svr.fit_svr(inputs, targets[:, j], nu=config.nu, C=config.c,
                                kernel_scale=scale, max_samples=None)
            if len(config.kernel_scales) == 1:
                best = (0.0, scale, model)
                break
            error = float(np.std(np.asarray(predict(model, val_raw)) - val_targets[:, j]))
            if best is None or error < best[0]:
                best = (error, scale, model)
        models[name], chosen[name] = best[2], best[1]
    return svr.SVREstimator(**models), chosen
