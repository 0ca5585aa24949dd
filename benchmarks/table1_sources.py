"""Table I for both calibration data sources: the planar sensor model and the MJX model's mount.

Issue 13's cross-check. The calibration procedure of SPEC §8 (:mod:`jaxslide.estimation.
calibration`) is generated twice from one config and seed, with ``source = "planar"`` (the
planar simulator's sensor model) and ``source = "mujoco"`` (the MJX backend's shell on its
compliant mount, read by MuJoCo's F/T sensor): the same grid, profiles, random streams, noise
draws and reference wrench, only the on-board reading differs. Then:

- ``reading_difference``: RMS per channel (F_x, F_y, F_z, M_x, M_y, M_z) of mujoco − planar raw
  readings on the same applied forces, per split and over all (the noise draws are shared and
  cancel), next to each channel's RMS reading: the planar sensor model's error against
  MuJoCo's mount;
- an LSTM trained on each source (:func:`jaxslide.estimation.train.train_lstm`, the training
  config's defaults, as ``jaxslide estimator train``; ``--epochs`` as the README's run, 8);
- Table I (:func:`jaxslide.estimation.evaluate.evaluate`, as ``jaxslide estimator evaluate``)
  of the raw reading and of each LSTM on its own source's splits and crossed (the planar-
  trained model on the mujoco test sets and vice versa), printed side by side with the
  paper's RNN;
- the generation time of each source for ``--small-config`` and ``--config`` (wall time, the
  first call including compilation, then a second call where asked).

    python benchmarks/table1_sources.py --json benchmarks/results/table1_sources_cpu.json
    python benchmarks/table1_sources.py --quick --json /tmp/t.json   # smoke: small config
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_sim import device_info, versions, write_json  # noqa: E402
from jaxslide.config.train import TrainingConfig  # noqa: E402
from jaxslide.estimation import calibration as cal  # noqa: E402
from jaxslide.estimation import evaluate, train  # noqa: E402

SOURCES = cal.SOURCES
CHANNELS = ("F_x", "F_y", "F_z", "M_x", "M_y", "M_z")
#: Table I columns: (label, trained on, evaluated on); None: the raw reading.
COLUMNS = [("raw planar", None, "planar"), ("raw mujoco", None, "mujoco"),
           ("LSTM planar→planar", "planar", "planar"), ("LSTM mujoco→mujoco", "mujoco", "mujoco"),
           ("LSTM planar→mujoco", "planar", "mujoco"), ("LSTM mujoco→planar", "mujoco", "planar")]


def timed_generation(config, repeat: bool) -> tuple[dict, dict]:
    """(splits, {first_s, second_s?}) of one config: the first call compiles."""
    t0 = time.perf_counter()
    splits = cal.generate_calibration(config)
    times = {"first_s": time.perf_counter() - t0}
    if repeat:
        t0 = time.perf_counter()
        again = cal.generate_calibration(config)
        times["second_s"] = time.perf_counter() - t0
        for name in splits:  # same config, identical arrays
            assert np.array_equal(again[name].measured, splits[name].measured), name
    recordings = sum(d.num_sequences for d in splits.values())
    times.update(recordings=recordings, samples=int(sum(d.measured.shape[0]
                                                        for d in splits.values())))
    return splits, times


def reading_difference(planar: dict, mujoco: dict) -> dict:
    """RMS per channel of mujoco − planar raw readings, per split and pooled, and the RMS of
    each source's reading [N, N·m]."""
    out = {}
    names = list(planar) + ["all"]
    for name in names:
        if name == "all":
            p = np.concatenate([d.measured for d in planar.values()])
            m = np.concatenate([d.measured for d in mujoco.values()])
        else:
            assert np.array_equal(planar[name].applied, mujoco[name].applied), name
            p, m = planar[name].measured, mujoco[name].measured
        p, m = p.astype(np.float64), m.astype(np.float64)
        rms = lambda x: dict(zip(CHANNELS, np.sqrt(np.mean(x**2, 0)).tolist()))  # noqa: E731
        out[name] = {"rms_difference": rms(m - p), "max_abs_difference":
                     dict(zip(CHANNELS, np.abs(m - p).max(0).tolist())),
                     "rms_planar": rms(p), "rms_mujoco": rms(m)}
    return out


def table(rows: list[dict]) -> str:
    """Splits × axes, the columns of :data:`COLUMNS` and the paper's RNN."""
    index = {(r["column"], r["split"], r["axis"]): r for r in rows}
    splits = list(dict.fromkeys(r["split"] for r in rows))
    head = ["split", "axis"] + [c[0] for c in COLUMNS] + ["paper RNN"]
    lines = []
    for split in splits:
        for k, axis in enumerate(evaluate.AXES):
            cells = [split, f"{axis} [{evaluate.UNITS[k]}]"]
            for label, _, _ in COLUMNS:
                r = index.get((label, split, axis))
                cells.append("" if r is None else f"{r['mean']:+.2f} ± {r['std']:.2f}")
            paper = evaluate.PAPER_TABLE_I.get(("lstm", "train" if split == "train" else "test"))
            cells.append(f"{paper[k][0]:+.2f} ± {paper[k][1]:.2f}"
                         if split in ("train", "test") else "")
            lines.append(cells)
    widths = [max(len(str(c)) for c in col) for col in zip(head, *lines)]
    fmt = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join([fmt.format(*head), fmt.format(*["-" * w for w in widths])]
                     + [fmt.format(*c) for c in lines])


def run(args) -> dict:
    small = cal.load_calibration_config(args.small_config)
    full = small if args.quick else cal.load_calibration_config(args.config)
    report = {"benchmark": "table1_sources", "device": device_info(), "versions": versions(),
              "config": str(args.small_config if args.quick else args.config),
              "epochs": args.epochs, "generation": {}}
    if not args.quick:
        for source in SOURCES:
            _, times = timed_generation(dataclasses.replace(small, source=source), repeat=True)
            report["generation"][f"small_{source}"] = times
            print(f"generate {args.small_config} source={source}: {times}", flush=True)
    data = {}
    for source in SOURCES:
        data[source], times = timed_generation(dataclasses.replace(full, source=source),
                                               repeat=False)
        report["generation"][f"full_{source}"] = times
        print(f"generate {report['config']} source={source}: {times}", flush=True)

    report["reading_difference"] = reading_difference(data["planar"], data["mujoco"])
    pooled = report["reading_difference"]["all"]
    print("raw reading, mujoco - planar, RMS per channel over all splits [N, N·m]:")
    for ch in CHANNELS:
        print(f"  {ch}: {pooled['rms_difference'][ch]:.4f}  (max {pooled['max_abs_difference'][ch]:.3f}; "
              f"RMS reading planar {pooled['rms_planar'][ch]:.3f}, mujoco {pooled['rms_mujoco'][ch]:.3f})")

    training = TrainingConfig(epochs=args.epochs)
    weights, report["training"] = {}, {}
    for source in SOURCES:
        t0 = time.perf_counter()
        weights[source], history = train.train_lstm(data[source], training, progress=False)
        report["training"][source] = {"seconds": time.perf_counter() - t0, "history": history}
        print(f"LSTM on {source}: {args.epochs} epochs in {time.perf_counter() - t0:.1f} s, best "
              f"validation loss {min(h['validation_loss'] for h in history):.5f}", flush=True)

    rows = []
    for label, trained, evaluated in COLUMNS:
        models = evaluate.model_functions(None if trained is None else weights[trained])
        name = "raw" if trained is None else "lstm"
        splits = data[evaluated]
        if trained is not None and trained != evaluated:  # crossed: the test sets only
            splits = {k: v for k, v in splits.items() if k.startswith("test_")}
        for r in evaluate.evaluate(splits, {name: models[name]}, timing=False):
            rows.append({**r, "column": label, "trained_on": trained, "evaluated_on": evaluated})
    report["table1"] = rows
    print("Table I: estimation error (estimate - applied), mean ± std; 'A→B': trained on A, "
          "evaluated on B; test pools the per-profile test sets")
    print(table(rows))
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "calibration.toml"),
                        help="calibration config of the table (default configs/calibration.toml)")
    parser.add_argument("--small-config", default=str(ROOT / "configs" / "calibration_small.toml"),
                        help="the small config timed as well")
    parser.add_argument("--epochs", type=int, default=TrainingConfig().epochs,
                        help="LSTM epochs per source (default 8, the README's run)")
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: the small config only, for both timing and the table")
    parser.add_argument("--json", help="write the report here")
    args = parser.parse_args(argv)
    if args.epochs < 1:
        parser.error(f"--epochs {args.epochs}: must be at least 1")
    for flag, path in (("--config", args.config), ("--small-config", args.small_config)):
        if not Path(path).is_file():
            parser.error(f"{flag} {path}: no such file")
    report = run(args)
    if args.json:
        write_json(args.json, report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
