"""``jaxslide safety``: ISO/TS 15066 exceedance statistics of gain sets over a stream of
scenario chunks, with exact bounds, paired differences, the worst collisions and a report.

Each chunk (:func:`jaxslide.safety.sampling.draw_chunk`) is simulated once per gain set on
the same scenarios; the per-scenario metrics are folded into one
:class:`jaxslide.safety.stats.SafetyCounts` per set and one
:class:`jaxslide.safety.stats.PairedCounts` per pair of sets, and then dropped, so memory
does not grow with the number of scenarios. After every chunk the accumulators go to
``DIR/checkpoint.npz`` (atomically): ``--resume`` continues a stopped run, or extends a
finished one to a larger ``--count`` (the scenario stream is the same; only the count may
change). The groups are pedestrian type × behaviour × nominal speed × impact angle, fixed by
the config, so that every chunk counts into the same bins.

The controller runs in its exact mode (the runtime's; a config's smooth mode is for
gradients), the simulation on the config's backend, estimator and plant.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxslide import grouping
from jaxslide.checkpoint import load_checkpoint, save_checkpoint, write_text_atomic
from jaxslide.config.run import RunConfig
from jaxslide.control.sliding_ds import CONTROLLERS, SlidingDSGains
from jaxslide.grouping import Grouping
from jaxslide.model.scenarios import BEHAVIOURS, PEDESTRIAN_TYPES, ScenarioConfig, Scenarios
from jaxslide.safety.sampling import Proposal, check_proposal_config, draw_chunk
from jaxslide.safety.stats import (CONFIDENCE, EVENTS, PairedCounts, SafetyChunk, SafetyCounts,
                                   SafetySpec)
from jaxslide.simulate import SimParams, simulate
from jaxslide.validate import ConfigError

#: Default number of scenarios and chunk size, per platform (a CPU run of the default
#: config, 10 s horizons, takes about a minute per gain set; a GPU run 10⁶ scenarios).
DEFAULT_COUNT = {"cpu": 8192, "gpu": 1_048_576}
DEFAULT_CHUNK = {"cpu": 2048, "gpu": 131_072}
#: Largest chunk (the scenario generator's count limit).
MAX_CHUNK = 1_000_000
#: Largest number of scenarios of one run.
MAX_COUNT = 10**10
#: The worst collisions (largest peak force) kept per gain set.
WORST_KEPT = 10
#: Conditions of the safety groups, in the order they are crossed.
PARTS = ("pedestrian", "behaviour", "speed", "impact_angle")
#: Impact-angle bins over the config's range; speed bins over speed_range (a speed list is
#: grouped by value).
ANGLE_BINS = 5
SPEED_BINS = 4
#: Gain sets named instead of given by a file: the paper's gains with the sliding DS, the
#: config's [controller] as it is, and the other controllers with the config's gains.
NAMED_SETS = ("paper", "config") + tuple(k for k in CONTROLLERS if k != "sliding_ds")
#: Gain-set labels: letters, digits, '_', '-', '.'.
LABEL_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")
CHECKPOINT = "checkpoint.npz"
RESULT = "safety.json"


# --------------------------------------------------------------------------- gain sets

@dataclasses.dataclass(frozen=True)
class GainSet:
    """One controller to assess: ``label`` (names it in tables and files), ``source`` (how it
    was given: a NAMED_SETS name or a gains.json path), the simulation parameters."""

    label: str
    source: str
    params: SimParams

    def describe(self) -> dict[str, Any]:
        c = self.params.controller
        return {"label": self.label, "source": self.source, "controller": c.kind,
                "gains": {f.name: float(getattr(c.sliding, f.name))
                          for f in dataclasses.fields(SlidingDSGains)}}


def gain_set(spec: str, base: SimParams) -> GainSet:
    """``[LABEL=]SOURCE``: SOURCE a NAMED_SETS name or a gains.json (or a tuning run's
    folder holding one), applied to the config's parameters ``base``; LABEL defaults to the
    name, or to the file's folder name."""
    from jaxslide.export import read_gains  # names the file in its errors

    label, sep, source = spec.partition("=")
    if not sep:
        label, source = "", spec
    if not source:
        raise ConfigError(f"--gains {spec!r}: expected [LABEL=]SOURCE with SOURCE one of "
                          f"{', '.join(NAMED_SETS)} or a gains.json")
    controller = base.controller.replace(mode="exact")
    if source in NAMED_SETS:
        if source == "paper":
            controller = controller.replace(kind="sliding_ds", sliding=SlidingDSGains())
        elif source != "config":
            controller = controller.replace(kind=source)
        label = label or source
    else:
        path = Path(source)
        if path.is_dir():
            path = path / "gains.json"
        if not path.is_file():
            raise FileNotFoundError(f"--gains {spec!r}: no such file {path} (allowed: "
                                    f"{', '.join(NAMED_SETS)}, a gains.json or a tuning run's "
                                    f"folder)")
        controller = controller.replace(kind="sliding_ds", sliding=read_gains(path))
        label = label or (path.parent.name if path.name == "gains.json" and path.parent.name
                          else path.stem)
        source = str(path)
    bad = sorted(set(label) - LABEL_CHARS)
    if bad:
        raise ConfigError(f"--gains {spec!r}: label {label!r} has characters {bad} (allowed: "
                          f"letters, digits, '_', '-', '.')")
    return GainSet(label, source, base.replace(controller=controller))


def gain_sets(specs, base: SimParams) -> list[GainSet]:
    """The gain sets of ``--gains`` (module doc of :func:`gain_set`), labels distinct."""
    if not specs:
        raise ConfigError(f"--gains: give at least one gain set ({', '.join(NAMED_SETS)} or a "
                          f"gains.json)")
    sets = [gain_set(s, base) for s in specs]
    labels = [s.label for s in sets]
    twice = sorted({x for x in labels if labels.count(x) > 1})
    if twice:
        raise ConfigError(f"--gains: label(s) {twice} given twice; name them LABEL=SOURCE")
    return sets


# --------------------------------------------------------------------------- groups

def condition_parts(scenarios: Scenarios, config: ScenarioConfig) -> list[Grouping]:
    """The PARTS groupings of a chunk, with bins fixed by the config (not by the chunk)."""
    speed = np.asarray(scenarios.nominal_speed, float)
    if config.speed_range is None:
        levels = tuple(sorted(set(float(v) for v in config.speeds)))
        speeds = grouping.by_levels("speed", speed, levels)
    else:
        speeds = grouping.by_range("speed", speed, *config.speed_range, SPEED_BINS, "m/s")
    angles = grouping.by_range("impact_angle", np.asarray(scenarios.impact_angle, float),
                               *config.impact_angle_range, ANGLE_BINS, "rad")
    return [grouping.by_pedestrian(scenarios), grouping.by_behaviour(scenarios), speeds, angles]


def safety_grouping(scenarios: Scenarios, config: ScenarioConfig) -> Grouping:
    return grouping.cross(*condition_parts(scenarios, config))


def condition_centres(scenarios: Scenarios, config: ScenarioConfig) -> dict[str, list]:
    """Numeric value of each speed and angle bin [m/s, rad], for plots."""
    parts = condition_parts(scenarios, config)
    return {p.name: list(p.centres) for p in parts if p.centres is not None}


# --------------------------------------------------------------------------- settings

@dataclasses.dataclass(frozen=True)
class SafetySettings:
    """count: scenarios N;  chunk: scenarios per chunk;  proposal: importance sampling, or
    None for plain sampling;  confidence: of every interval;  horizon [s]."""

    count: int
    chunk: int
    proposal: Proposal | None = None
    confidence: float = CONFIDENCE
    horizon: float = 10.0

    def __post_init__(self):
        for name, value, lo, hi in (("count", self.count, 1, MAX_COUNT),
                                    ("chunk", self.chunk, 1, MAX_CHUNK)):
            if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
                raise ConfigError(f"--{name} = {value!r} is outside the allowed range "
                                  f"[{lo}, {hi}]")
        if not 0.0 < self.confidence < 1.0:
            raise ConfigError(f"--confidence = {self.confidence} is outside the allowed range "
                              f"(0, 1)")
        if not (math.isfinite(self.horizon) and 0.0 < self.horizon <= 120.0):
            raise ConfigError(f"--horizon = {self.horizon} is outside the allowed range "
                              f"(0, 120] s")


def default_size(platform: str) -> tuple[int, int]:
    """(count, chunk) defaults of a platform: the GPU's for gpu/cuda/rocm, else the CPU's."""
    key = "gpu" if platform in ("gpu", "cuda", "rocm") else "cpu"
    return DEFAULT_COUNT[key], DEFAULT_CHUNK[key]


def _fingerprint(run: RunConfig, sets: list[GainSet], settings: SafetySettings,
                 source: dict) -> str:
    """What a resumed run must share with the checkpoint: everything but the count."""
    doc = {"source": source, "scenarios": dataclasses.asdict(run.scenarios),
           "sets": [s.describe() for s in sets], "chunk": settings.chunk,
           "proposal": None if settings.proposal is None else dataclasses.asdict(
               settings.proposal),
           "confidence": settings.confidence, "horizon": settings.horizon}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


# --------------------------------------------------------------------------- state

@dataclasses.dataclass
class Worst:
    """The WORST_KEPT scenarios of largest peak force seen so far, of one gain set: per
    entry its peak force [N], chunk, index in the chunk and the conditions."""

    peak: np.ndarray  # (K,)
    chunk: np.ndarray  # (K,) int
    index: np.ndarray  # (K,) int
    speed: np.ndarray  # (K,) [m/s]
    angle: np.ndarray  # (K,) γ₀ [rad]
    behaviour: np.ndarray  # (K,) int
    pedestrian: np.ndarray  # (K,) int

    @classmethod
    def empty(cls) -> Worst:
        return cls(np.zeros(0), np.zeros(0, int), np.zeros(0, int), np.zeros(0), np.zeros(0),
                   np.zeros(0, int), np.zeros(0, int))

    def update(self, peak, chunk: int, scenarios: Scenarios, rows: slice) -> Worst:
        """Fold in the scenarios ``rows`` of chunk ``chunk`` (``peak``: their peak forces)."""
        index = np.arange(rows.start, rows.stop)
        new = Worst(np.asarray(peak, float), np.full(index.size, chunk), index,
                    np.asarray(scenarios.nominal_speed[rows], float),
                    np.asarray(scenarios.impact_angle[rows], float),
                    np.asarray(scenarios.behaviour[rows], int),
                    np.asarray(scenarios.ped_type[rows, 0], int))
        both = {f.name: np.concatenate([getattr(self, f.name), getattr(new, f.name)])
                for f in dataclasses.fields(self)}
        # largest peak first; ties by stream order, so the result does not depend on chunking
        order = np.lexsort((both["index"], both["chunk"], -both["peak"]))[:WORST_KEPT]
        return Worst(**{k: v[order] for k, v in both.items()})

    def entries(self) -> list[dict]:
        return [{"peak_force": float(self.peak[i]), "chunk": int(self.chunk[i]),
                 "index": int(self.index[i]), "speed": float(self.speed[i]),
                 "impact_angle": float(self.angle[i]),
                 "behaviour": BEHAVIOURS[int(self.behaviour[i])],
                 "pedestrian": PEDESTRIAN_TYPES[int(self.pedestrian[i])]}
                for i in range(self.peak.size)]


def _counts_arrays(c: SafetyCounts) -> dict[str, np.ndarray]:
    return {f.name: np.asarray(getattr(c, f.name)) for f in dataclasses.fields(c)
            if f.name != "spec"}


def _counts_from(spec: SafetySpec, arrays: dict) -> SafetyCounts:
    fields = {k: np.asarray(v) for k, v in arrays.items()}
    fields["weighted"] = bool(fields["weighted"])
    return SafetyCounts(spec=spec, **fields)


@dataclasses.dataclass
class SafetyState:
    """Everything a run accumulates: per set its counts and worst collisions, per pair of
    sets (i < j, in --gains order) the paired tables, and how many scenarios of the stream
    are counted (the first ``done``)."""

    counts: list[SafetyCounts]
    worst: list[Worst]
    pairs: dict[tuple[int, int], PairedCounts]
    done: int = 0
    seconds: float = 0.0

    @classmethod
    def empty(cls, spec: SafetySpec, sets: int, paired: bool) -> SafetyState:
        pairs = ({(i, j): PairedCounts.empty(spec) for i in range(sets)
                  for j in range(i + 1, sets)} if paired else {})
        return cls([SafetyCounts.empty(spec) for _ in range(sets)],
                   [Worst.empty() for _ in range(sets)], pairs)

    def tree(self) -> dict:
        return {"counts": [_counts_arrays(c) for c in self.counts],
                "worst": [dataclasses.asdict(w) for w in self.worst],
                "pairs": {f"{i}-{j}": p.table for (i, j), p in self.pairs.items()}}

    def save(self, path: Path, fingerprint: str, settings: SafetySettings) -> None:
        save_checkpoint(path, self.tree(), {
            "fingerprint": fingerprint, "done": self.done, "seconds": self.seconds,
            "count": settings.count})

    @classmethod
    def load(cls, path: Path, spec: SafetySpec, sets: int, paired: bool,
             fingerprint: str) -> SafetyState:
        def same_run(meta):
            if meta.get("fingerprint") != fingerprint:
                raise ConfigError(f"{path}: the checkpoint is of another run (config, gain "
                                  f"sets, chunk, proposal, confidence or horizon differ; only "
                                  f"--count may change on --resume)")

        # NumPy leaves: the counts are int64 and the sums float64, whatever JAX's x64 says
        tree, meta = load_checkpoint(path, cls.empty(spec, sets, paired).tree(), numpy=True,
                                     check_meta=same_run)
        state = cls([_counts_from(spec, a) for a in tree["counts"]],
                    [Worst(**w) for w in tree["worst"]],
                    {tuple(int(x) for x in k.split("-")): PairedCounts(spec, v)
                     for k, v in tree["pairs"].items()},
                    done=int(meta["done"]), seconds=float(meta["seconds"]))
        return state


# --------------------------------------------------------------------------- the run

def _chunk_results(metrics, group, weight, rows: slice) -> SafetyChunk:
    take = lambda x: np.asarray(x)[rows]  # noqa: E731
    return SafetyChunk.from_metrics(jax.tree_util.tree_map(take, metrics), group[rows],
                                    None if weight is None else weight[rows])


def run_safety(run: RunConfig, sets: list[GainSet], settings: SafetySettings, out,
               *, source: dict | None = None, resume: bool = False,
               progress: bool = True) -> dict[str, Any]:
    """Simulate ``settings.count`` scenarios of ``run.scenarios`` under every gain set, in
    chunks, and write ``out``/safety.json, report.pdf and report.png (module doc). Returns
    the safety.json document."""
    from tqdm import tqdm

    from jaxslide.safety import report
    from jaxslide.startup import device_summary

    if settings.proposal is not None:
        check_proposal_config(run.scenarios)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sim = dataclasses.replace(run.sim, horizon=settings.horizon, record=False)
    probe, _ = draw_chunk(run.scenarios, 0, 1, settings.proposal)
    spec = SafetySpec.from_grouping(safety_grouping(probe, run.scenarios),
                                    confidence=settings.confidence)
    paired = settings.proposal is None and len(sets) > 1
    fingerprint = _fingerprint(run, sets, settings, source or {})
    checkpoint = out / CHECKPOINT
    if resume:
        if not checkpoint.is_file():
            raise FileNotFoundError(f"--resume: no checkpoint {checkpoint}")
        state = SafetyState.load(checkpoint, spec, len(sets), paired, fingerprint)
        if settings.count < state.done:
            raise ConfigError(f"--count = {settings.count} is below the {state.done} "
                              f"scenarios {checkpoint} has counted (allowed: at least "
                              f"{state.done} with --resume)")
    else:
        state = SafetyState.empty(spec, len(sets), paired)
    bar = tqdm(total=settings.count, initial=state.done, disable=not progress,
               unit="scenario", desc="safety", dynamic_ncols=True)
    start = time.perf_counter() - state.seconds
    # Chunk c holds stream scenarios [c·chunk, (c+1)·chunk); a run that stopped inside a
    # chunk (its count not a multiple of the chunk) resumes inside it.
    chunk = state.done // settings.chunk
    pending = draw_chunk(run.scenarios, chunk, settings.chunk, settings.proposal) \
        if state.done < settings.count else None
    while state.done < settings.count:
        scenarios, weight = pending
        offset = chunk * settings.chunk
        rows = slice(state.done - offset, min(settings.chunk, settings.count - offset))
        results = [simulate(s.params, scenarios, sim).metrics for s in sets]  # dispatched
        group = safety_grouping(scenarios, run.scenarios).index
        # draw the next chunk on the host while the devices run this one
        pending = draw_chunk(run.scenarios, chunk + 1, settings.chunk, settings.proposal) \
            if offset + settings.chunk < settings.count else None
        chunks = [_chunk_results(jax.device_get(m), group, weight, rows) for m in results]
        for k, c in enumerate(chunks):
            state.counts[k] = state.counts[k].update(c)
            state.worst[k] = state.worst[k].update(c.peak_force, chunk, scenarios, rows)
        for (i, j), p in state.pairs.items():
            state.pairs[(i, j)] = p.update(chunks[i], chunks[j])
        chunk += 1
        state.done = offset + rows.stop
        state.seconds = time.perf_counter() - start
        state.save(checkpoint, fingerprint, settings)
        bar.update(rows.stop - rows.start)
        first = state.counts[0]
        drawn = first.events[:, EVENTS.index("transient")].sum() / first.n.sum()
        bar.set_postfix_str(f"{sets[0].label}: transient {drawn:.2e}")
    bar.close()
    doc = _document(run, sets, settings, state, spec, probe, source, device_summary())
    write_text_atomic(out / RESULT, json.dumps(doc))
    doc["files"] = [str(p) for p in report.write_report(doc, out)]
    return doc


def _trim_entries(entries, keep_tail: bool) -> list:
    for entry in entries:
        if "peak_force" in entry:
            pf = entry["peak_force"]
            tail = np.asarray(pf["tail"])
            last = int(np.flatnonzero(tail)[-1]) + 1 if tail.any() else 0
            # the tail from edge 0 up to the last edge below the largest peak (zero after)
            entry["peak_force"] = ({"max": pf["max"], "tail": pf["tail"][:last]} if keep_tail
                                   else {"max": pf["max"]})
        if "weighted" in entry and not keep_tail:
            entry["weighted"].pop("peak_force_tail", None)
    return entries


def _trim(result: dict) -> dict:
    """A SafetyCounts.result() with the peak-force histogram overall only: the marginals
    keep its tail, the ~10² groups of 4 crossed conditions only the largest peak."""
    _trim_entries(result["groups"], keep_tail=False)
    for entries in result["marginals"].values():
        _trim_entries(entries, keep_tail=True)
    return result


def _document(run, sets, settings, state, spec, probe, source, device) -> dict[str, Any]:
    from jaxslide.tune.sensitivity.study import versions

    results = {}
    for s, c, w in zip(sets, state.counts, state.worst):
        results[s.label] = {**_trim(c.result()),
                            "speed_angle": _trim_entries(c.pooled(("speed", "impact_angle")),
                                                         keep_tail=False),
                            "worst": w.entries()}
    # per pair overall and per condition; the per-group tables stay in the checkpoint
    differences = [{"a": sets[i].label, "b": sets[j].label,
                    **{k: v for k, v in p.result().items() if k != "groups"}}
                   for (i, j), p in state.pairs.items()]
    return {
        "config": {"source": source, "scenarios": dataclasses.asdict(run.scenarios),
                   "count": settings.count, "chunk": settings.chunk,
                   "sampling": "plain" if settings.proposal is None else "importance",
                   "proposal": None if settings.proposal is None
                   else dataclasses.asdict(settings.proposal),
                   "confidence": settings.confidence, "horizon": settings.horizon,
                   "controller_mode": "exact", "backend": run.sim.backend,
                   "estimator": run.sim.estimator, "parts": list(spec.parts),
                   "centres": condition_centres(probe, run.scenarios)},
        "events": list(EVENTS),
        "gain_sets": [s.describe() for s in sets],
        "results": results,
        "differences": differences,
        "rollouts": settings.count * len(sets),
        "seconds": state.seconds,
        "device": device,
        "versions": versions(),
    }
