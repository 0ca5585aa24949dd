"""Exceedance statistics of the ISO/TS 15066 limits over a stream of scenarios.

``jaxslide safety`` simulates N scenarios in chunks; each chunk's per-scenario metrics
(:class:`jaxslide.metrics.Metrics`) go into a :class:`SafetyChunk`, which
:meth:`SafetyCounts.update` folds into per-group counts and sums. Memory depends on the
number of groups B and of peak-force histogram bins H, never on N; chunks may be folded in
any order and partial accumulators merged (:meth:`SafetyCounts.merge`), with the counts
exact and the sums equal up to float rounding.

Events, per scenario (thresholds in :class:`SafetySpec`; the lower-leg limits of
ISO/TS 15066 Annex A are the only body region the model contacts, SPEC §6):

- ``transient``: the force exceeded the transient limit (260 N) at least once:
  ``peak_force > transient_limit`` (the bumper-arc force) or ``time_above_transient > 0``
  (any control period with the force on one pedestrian, bumper or hull, above it). The union
  is the conservative reading of the two metrics.
- ``quasi_static``: the force on a pedestrian stayed above the quasi-static limit (130 N)
  for longer, in total, than ``quasi_static_grace`` (0.5 s: ISO/TS 15066 treats a contact
  that lasts longer than that as quasi-static, so the transient allowance no longer covers
  it): ``time_above_quasi_static > quasi_static_grace``. The metric counts time over the
  whole run, which includes the impact.
- ``sliding``: the force on the bumper exceeded the quasi-static limit during the sliding
  phase, the part of the contact the sliding DS regulates (after the force settled, or from
  0.5 s after the onset where it never did; :mod:`jaxslide.metrics`):
  ``sliding_time_above_quasi_static > 0``.
- ``bystander``: a contact episode (above the metrics' ``event_force``, 5 N) with a
  bystander, a pedestrian other than the one the scenario aims at:
  ``bystander_collisions > 0``.
- ``hull``: more than ``event_force`` on the rigid, unsensed hull in some control period:
  ``hull_contact_time > 0``. (Not the smooth ``hull_impulse``: its arc weight leaks a small
  share of every bumper contact into it, a few N·s over a long sliding contact.)
- ``frozen``: the robot froze: ``frozen_time > frozen_threshold``.

Intervals:

- plain sampling: the exact Clopper–Pearson interval of each fraction (:func:`clopper_pearson`);
- importance sampling (weights w_i = p(x_i)/q(x_i) up to a constant, scenarios drawn from a
  proposal q): the self-normalised estimate p̂ = Σ w x / Σ w, its delta-method standard
  error se² = Σ w² (x - p̂)² / (Σ w)², the effective sample size (Σ w)² / Σ w², and the
  Korn–Graubard interval: the Clopper–Pearson interval evaluated at the effective counts
  n* = p̂ (1 - p̂) / se², k* = p̂ n* (n* the Kish effective sample size where p̂ is 0 or 1;
  Korn & Graubard, Survey Methodology 24, 1998), so that an
  event never drawn still gets an upper bound, 1 - (α/2)^(1/n*). It is approximate: its
  coverage rests on se, which can be poor when few draws carry the weight. Draw from a
  defensive mixture q = α p + (1 - α) q' (Hesterberg, Technometrics 37, 1995), which bounds
  the weights by 1/α: with a proposal q' alone that leaves the bulk of p uncovered, Σ w is
  carried by a few draws and the self-normalised estimate is far off while its standard
  error looks small. Check it against plain sampling where both are feasible (README,
  "Safety evidence");
- two gain sets on the same scenarios: Newcombe's hybrid score interval for the difference
  of paired proportions (:func:`paired_difference`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from scipy import stats as sps

from jaxslide.grouping import Grouping, by_behaviour, by_pedestrian, cross
from jaxslide.model.params import ISO_LOWER_LEG_TRANSIENT_LIMIT

#: Default confidence level of every interval.
CONFIDENCE = 0.95
#: ISO/TS 15066: a contact longer than this is quasi-static [s].
QUASI_STATIC_GRACE = 0.5
#: Frozen time above which a scenario counts as frozen [s].
FROZEN_THRESHOLD = 1.0
#: Default peak-force histogram: 5 N bins from 0 to 1000 N (plus one overflow bin) [N].
PEAK_FORCE_EDGES = tuple(np.linspace(0.0, 1000.0, 201).tolist())

#: The per-scenario events counted (module doc), in the order of the count arrays.
EVENTS = ("transient", "quasi_static", "sliding", "bystander", "hull", "frozen")
#: The per-scenario exposures summed, Metrics fields, in the order of the sum arrays.
QUANTITIES = ("time_above_quasi_static", "impulse_above_quasi_static",
              "time_above_transient", "impulse_above_transient",
              "sliding_time_above_quasi_static", "sliding_impulse_above_quasi_static",
              "bystander_impulse", "hull_contact_time", "frozen_time")
#: Units of QUANTITIES.
QUANTITY_UNITS = {"time_above_quasi_static": "s", "impulse_above_quasi_static": "N·s",
                  "time_above_transient": "s", "impulse_above_transient": "N·s",
                  "sliding_time_above_quasi_static": "s",
                  "sliding_impulse_above_quasi_static": "N·s", "bystander_impulse": "N·s",
                  "hull_contact_time": "s", "frozen_time": "s"}
#: The Metrics fields a SafetyChunk holds: the peak force, the bystanders' contact episodes
#: and the QUANTITIES.
INPUTS = ("peak_force", "bystander_collisions") + QUANTITIES


# --------------------------------------------------------------------------- intervals

def _check_confidence(confidence) -> float:
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float, np.floating)) \
            or not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence = {confidence!r} is outside the allowed range (0, 1)")
    return float(confidence)


def _check_counts(**counts) -> dict[str, np.ndarray]:
    """Each argument an array of integer counts >= 0 (integer-valued floats accepted)."""
    out = {}
    for name, value in counts.items():
        a = np.asarray(value)
        if a.dtype == bool or not (np.issubdtype(a.dtype, np.integer)
                                   or np.issubdtype(a.dtype, np.floating)):
            raise ValueError(f"{name} = {value!r}: expected integer counts")
        if np.issubdtype(a.dtype, np.floating):
            bad = ~np.isfinite(a) | (a != np.round(a))
            if bad.any():
                raise ValueError(f"{name} = {float(a[bad].ravel()[0])}: expected an integer "
                                 f"count")
        a = a.astype(np.int64)
        if (a < 0).any():
            raise ValueError(f"{name} = {a[a < 0].ravel()[0]} is outside the allowed range "
                             f"[0, inf)")
        out[name] = a
    return out


def clopper_pearson(k, n, confidence: float = CONFIDENCE):
    """Exact two-sided Clopper–Pearson interval of a binomial proportion k/n.

    lo = B⁻¹(α/2; k, n - k + 1), hi = B⁻¹(1 - α/2; k + 1, n - k), α = 1 - confidence,
    with B⁻¹ the beta quantile; lo = 0 at k = 0 and hi = 1 at k = n (Clopper & Pearson,
    Biometrika 26, 1934). Its coverage is at least ``confidence`` for every true
    proportion, which is why a risk assessment quotes it for rare exceedances.

    k, n: integer counts of any broadcastable shapes, 0 <= k <= n, n >= 1.
    Returns (lo, hi) of the broadcast shape (floats for scalar inputs).
    """
    confidence = _check_confidence(confidence)
    c = _check_counts(k=k, n=n)
    k, n = np.broadcast_arrays(c["k"], c["n"])
    if (n < 1).any():
        raise ValueError(f"n = {n[n < 1].ravel()[0]} is outside the allowed range [1, inf)")
    if (k > n).any():
        bad = np.flatnonzero((k > n).ravel())[0]
        raise ValueError(f"k = {k.ravel()[bad]} is outside the allowed range "
                         f"[0, n = {n.ravel()[bad]}]")
    alpha = 1.0 - confidence
    # the beta parameters are kept valid where the closed-form end applies
    lo = np.where(k == 0, 0.0, sps.beta.ppf(alpha / 2, np.maximum(k, 1), n - k + 1))
    hi = np.where(k == n, 1.0, sps.beta.ppf(1 - alpha / 2, k + 1, np.maximum(n - k, 1)))
    return lo[()], hi[()]


def wilson(k, n, confidence: float = CONFIDENCE):
    """Wilson score interval of k/n (Wilson, JASA 22, 1927): the building block of
    Newcombe's paired interval. Same arguments and checks as :func:`clopper_pearson`."""
    clopper_pearson(k, n, confidence)  # the same validation
    k = np.asarray(k, float)
    n = np.asarray(n, float)
    z = sps.norm.ppf(0.5 + confidence / 2)
    centre = (k + z * z / 2) / (n + z * z)
    half = z / (n + z * z) * np.sqrt(k * (n - k) / n + z * z / 4)
    return np.clip(centre - half, 0.0, 1.0)[()], np.clip(centre + half, 0.0, 1.0)[()]


def paired_difference(n11, n10, n01, n00, confidence: float = CONFIDENCE):
    """Difference p_A - p_B of two exceedance fractions on the SAME scenarios, with
    Newcombe's hybrid score interval for paired proportions.

    n11: scenarios where both gain sets exceed, n10: only A, n01: only B, n00: neither
    (integer counts, any broadcastable shapes, n = n11 + n10 + n01 + n00 >= 1).
    Estimate δ = (n10 - n01) / n. With (l1, u1), (l2, u2) the Wilson intervals of
    p_A = (n11 + n10)/n and p_B = (n11 + n01)/n and φ the correlation of the 2×2 table
    (with Newcombe's continuity correction of its numerator: n11 n00 - n10 n01 is replaced
    by its excess over n/2 when positive, and by 0 when between 0 and n/2):

        lo = δ - √((p_A - l1)² - 2φ (p_A - l1)(u2 - p_B) + (u2 - p_B)²)
        hi = δ + √((u1 - p_A)² - 2φ (u1 - p_A)(p_B - l2) + (p_B - l2)²)

    This is method 10 of R. G. Newcombe, "Improved confidence intervals for the difference
    between binomial proportions based on paired data", Statistics in Medicine 17 (1998)
    2635–2650 (also in Altman et al., *Statistics with Confidence*, 2nd ed., 2000). Pairing
    matters: the same scenarios make the two fractions correlated, and the interval of the
    difference is then much narrower than that of two independent samples. Its coverage is
    close to nominal (not guaranteed) down to small counts, unlike the Wald interval.
    Returns (estimate, lo, hi), each of the broadcast shape.
    """
    confidence = _check_confidence(confidence)
    c = _check_counts(n11=n11, n10=n10, n01=n01, n00=n00)
    a, b, cc, d = np.broadcast_arrays(c["n11"], c["n10"], c["n01"], c["n00"])
    n = a + b + cc + d
    if (n < 1).any():
        raise ValueError(f"n11 + n10 + n01 + n00 = {n[n < 1].ravel()[0]} is outside the "
                         f"allowed range [1, inf)")
    pa, pb = (a + b) / n, (a + cc) / n
    l1, u1 = wilson(a + b, n, confidence)
    l2, u2 = wilson(a + cc, n, confidence)
    ad_bc = (a * d - b * cc).astype(float)
    ad_bc = np.where(ad_bc > n / 2, ad_bc - n / 2, np.where(ad_bc < 0, ad_bc, 0.0))
    margins = ((a + b) * (cc + d) * (a + cc) * (b + d)).astype(float)
    # an empty margin leaves φ undefined: 0 (no correlation) as in Newcombe's paper
    phi = np.where(margins > 0, ad_bc / np.sqrt(np.maximum(margins, 1.0)), 0.0)
    delta = (b - cc) / n
    lo = delta - np.sqrt(np.maximum((pa - l1) ** 2 - 2 * phi * (pa - l1) * (u2 - pb)
                                    + (u2 - pb) ** 2, 0.0))
    hi = delta + np.sqrt(np.maximum((u1 - pa) ** 2 - 2 * phi * (u1 - pa) * (pb - l2)
                                    + (pb - l2) ** 2, 0.0))
    return delta[()], np.maximum(lo, -1.0)[()], np.minimum(hi, 1.0)[()]


def korn_graubard(estimate, se, ess, confidence: float = CONFIDENCE):
    """Clopper–Pearson bounds at the effective counts of a weighted estimate (module doc).

    estimate, se: (E,) self-normalised fractions and their standard errors;  ess: Kish's
    effective sample size. Returns (lo, hi), (E,). Unlike Korn and Graubard's survey
    setting, n* is not capped at the number of draws: a proposal that puts more draws where
    the event happens is meant to estimate it better than that many plain draws."""
    estimate, se = np.asarray(estimate, float), np.asarray(se, float)
    inner = (estimate > 0) & (estimate < 1) & (se > 0)
    n_star = np.where(inner, estimate * (1 - estimate) / np.where(inner, se * se, 1.0), ess)
    n_star = np.maximum(n_star, 1.0)
    k = estimate * n_star
    alpha = 1.0 - _check_confidence(confidence)
    lo = np.where(estimate <= 0, 0.0,
                  sps.beta.ppf(alpha / 2, np.maximum(k, 1e-300), n_star - k + 1))
    hi = np.where(estimate >= 1, 1.0,
                  sps.beta.ppf(1 - alpha / 2, k + 1, np.maximum(n_star - k, 1e-300)))
    return lo, hi


# --------------------------------------------------------------------------- inputs

def scenario_grouping(scenarios) -> Grouping:
    """The groups of the safety statistics: pedestrian type (of pedestrian 0) × behaviour,
    every combination present or not, so that every chunk has the same B bins."""
    return cross(by_pedestrian(scenarios), by_behaviour(scenarios))


@dataclasses.dataclass(frozen=True)
class SafetySpec:
    """What is counted: the groups, the event thresholds, the histogram, the confidence.

    labels: (B,) the groups' labels (tuples for a crossed grouping);  parts: names of the
    crossed conditions, one per entry of a tuple label (() for a plain grouping);
    transient_limit [N];  quasi_static_grace [s];  frozen_threshold [s] (module doc);  peak_edges: (H + 1,) increasing histogram edges of the
    peak force [N] (bin h holds edges[h] <= f < edges[h + 1]; below edges[0] counts in bin 0,
    at or above edges[-1] in an overflow bin H);  confidence: of every interval.
    """

    labels: tuple
    parts: tuple = ()
    transient_limit: float = ISO_LOWER_LEG_TRANSIENT_LIMIT
    quasi_static_grace: float = QUASI_STATIC_GRACE
    frozen_threshold: float = FROZEN_THRESHOLD
    peak_edges: tuple = PEAK_FORCE_EDGES
    confidence: float = CONFIDENCE

    def __post_init__(self):
        if len(self.labels) < 1:
            raise ValueError("labels = (): at least one group is needed")
        for name in ("transient_limit", "quasi_static_grace", "frozen_threshold"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} = {value!r} is outside the allowed range [0, inf)")
        edges = np.asarray(self.peak_edges, float)
        if edges.ndim != 1 or edges.size < 2 or not np.all(np.diff(edges) > 0) \
                or not np.isfinite(edges).all():
            raise ValueError(f"peak_edges = {self.peak_edges!r}: expected at least 2 finite, "
                             f"strictly increasing edges [N]")
        _check_confidence(self.confidence)
        if self.parts and any(not isinstance(lab, tuple) or len(lab) != len(self.parts)
                              for lab in self.labels):
            raise ValueError(f"parts = {self.parts!r}: every label must be a tuple of "
                             f"{len(self.parts)} entries")

    @classmethod
    def from_grouping(cls, grouping: Grouping, **kwargs) -> SafetySpec:
        """The spec of ``grouping``'s bins (e.g. :func:`scenario_grouping`'s)."""
        if grouping.parts:
            return cls(labels=tuple(grouping.labels),
                       parts=tuple(p.name for p in grouping.parts), **kwargs)
        return cls(labels=tuple((lab,) for lab in grouping.labels), parts=(grouping.name,),
                   **kwargs)

    @property
    def size(self) -> int:
        return len(self.labels)


@dataclasses.dataclass(frozen=True)
class SafetyChunk:
    """One chunk of n scenarios' results (host NumPy arrays, all of shape (n,)).

    The INPUTS: peak_force [N], bystander_collisions [-] and the QUANTITIES (Metrics fields
    of the same names and units);
    group: int bin of each scenario in the spec's labels (-1: in no group; it counts in the
    overall figures only);  weight: importance weights p/q >= 0 (up to a common constant),
    or None for plain sampling (weight 1).
    """

    peak_force: np.ndarray
    time_above_quasi_static: np.ndarray
    impulse_above_quasi_static: np.ndarray
    time_above_transient: np.ndarray
    impulse_above_transient: np.ndarray
    sliding_time_above_quasi_static: np.ndarray
    sliding_impulse_above_quasi_static: np.ndarray
    bystander_impulse: np.ndarray
    hull_contact_time: np.ndarray
    bystander_collisions: np.ndarray
    frozen_time: np.ndarray
    group: np.ndarray
    weight: np.ndarray | None = None

    def __post_init__(self):
        names = INPUTS
        n = None
        for name in names + ("group", "weight"):
            value = getattr(self, name)
            if value is None:
                continue
            a = np.asarray(value)
            if a.ndim != 1:
                raise ValueError(f"{name}: expected shape (n,), got {a.shape}")
            if n is None:
                n = a.shape[0]
            elif a.shape[0] != n:
                raise ValueError(f"{name}: expected shape ({n},) like peak_force, got {a.shape}")
            if name == "group":
                if not np.issubdtype(a.dtype, np.integer):
                    raise ValueError(f"group: expected integer bins, got dtype {a.dtype}")
                a = a.astype(np.int64)
                if (a < -1).any():
                    raise ValueError(f"group = {a[a < -1][0]} is outside the allowed range "
                                     f"[-1, B)")
            else:
                a = a.astype(np.float64)
                if not np.isfinite(a).all():
                    raise ValueError(f"{name}: non-finite value {a[~np.isfinite(a)][0]}")
                if name == "weight" and (a < 0).any():
                    raise ValueError(f"weight = {a[a < 0][0]} is outside the allowed range "
                                     f"[0, inf)")
            object.__setattr__(self, name, a)

    @classmethod
    def from_metrics(cls, metrics, group, weight=None) -> SafetyChunk:
        """From a :class:`jaxslide.metrics.Metrics` of a chunk (or any object with those
        fields), the group index of each scenario (:attr:`Grouping.index`) and optional
        importance weights."""
        fields = {name: np.asarray(getattr(metrics, name)) for name in INPUTS}
        return cls(**fields, group=np.asarray(group),
                   weight=None if weight is None else np.asarray(weight))

    def __len__(self) -> int:
        return self.peak_force.shape[0]

    def events(self, spec: SafetySpec) -> np.ndarray:
        """(n, len(EVENTS)) bool: each scenario's events (module doc)."""
        return np.stack([
            (self.peak_force > spec.transient_limit) | (self.time_above_transient > 0),
            self.time_above_quasi_static > spec.quasi_static_grace,
            self.sliding_time_above_quasi_static > 0,
            self.bystander_collisions > 0,
            self.hull_contact_time > 0,
            self.frozen_time > spec.frozen_threshold], axis=1)

    def quantities(self) -> np.ndarray:
        """(n, len(QUANTITIES)) float64: each scenario's exposures."""
        return np.stack([getattr(self, name) for name in QUANTITIES], axis=1)

    def rows(self, spec: SafetySpec) -> np.ndarray:
        """(n,) accumulator row of each scenario: its group, or B for none."""
        if (self.group >= spec.size).any():
            raise ValueError(f"group = {self.group[self.group >= spec.size][0]} is outside "
                             f"the allowed range [-1, {spec.size})")
        return np.where(self.group < 0, spec.size, self.group)


def _group_sum(rows, values, count, dtype):
    """(count, C) sums of (n, C) ``values`` by accumulator row."""
    out = np.zeros((count, values.shape[1]), dtype)
    np.add.at(out, rows, values.astype(dtype))
    return out


# --------------------------------------------------------------------------- accumulator

@dataclasses.dataclass(frozen=True)
class SafetyCounts:
    """Streaming accumulator of the safety statistics; memory O(B (E + Q + H)).

    Every array has B + 1 rows: one per group of ``spec``, then one for scenarios in no
    group. E = len(EVENTS), Q = len(QUANTITIES), H + 1 = len(spec.peak_edges).
    Immutable: :meth:`update` and :meth:`merge` return a new accumulator.
    """

    spec: SafetySpec
    n: np.ndarray  # (B+1,) int64 scenarios
    events: np.ndarray  # (B+1, E) int64 scenarios with each event
    sums: np.ndarray  # (B+1, Q) Σ y
    squares: np.ndarray  # (B+1, Q) Σ y²
    peak_max: np.ndarray  # (B+1,) largest peak force [N] (-inf: none yet)
    histogram: np.ndarray  # (B+1, H+1) int64 peak-force counts, last bin the overflow
    w: np.ndarray  # (B+1,) Σ w
    w2: np.ndarray  # (B+1,) Σ w²
    w_events: np.ndarray  # (B+1, E) Σ w x
    w2_events: np.ndarray  # (B+1, E) Σ w² x (x² = x)
    w_sums: np.ndarray  # (B+1, Q) Σ w y
    w2_sums: np.ndarray  # (B+1, Q) Σ w² y
    w2_squares: np.ndarray  # (B+1, Q) Σ w² y²
    w_histogram: np.ndarray  # (B+1, H+1) Σ w per peak-force bin
    weighted: bool = False  # some chunk carried importance weights

    @classmethod
    def empty(cls, spec: SafetySpec) -> SafetyCounts:
        rows, e, q, h = spec.size + 1, len(EVENTS), len(QUANTITIES), len(spec.peak_edges)
        return cls(spec=spec, n=np.zeros(rows, np.int64), events=np.zeros((rows, e), np.int64),
                   sums=np.zeros((rows, q)), squares=np.zeros((rows, q)),
                   peak_max=np.full(rows, -np.inf), histogram=np.zeros((rows, h), np.int64),
                   w=np.zeros(rows), w2=np.zeros(rows), w_events=np.zeros((rows, e)),
                   w2_events=np.zeros((rows, e)), w_sums=np.zeros((rows, q)),
                   w2_sums=np.zeros((rows, q)), w2_squares=np.zeros((rows, q)),
                   w_histogram=np.zeros((rows, h)))

    def update(self, chunk: SafetyChunk) -> SafetyCounts:
        """Fold one chunk in."""
        spec, count = self.spec, self.spec.size + 1
        rows = chunk.rows(spec)
        x = chunk.events(spec)
        y = chunk.quantities()
        w = np.ones(len(chunk)) if chunk.weight is None else chunk.weight
        edges = np.asarray(spec.peak_edges)
        bins = np.clip(np.searchsorted(edges, chunk.peak_force, side="right") - 1, 0,
                       edges.size - 1)
        histogram = np.zeros((count, edges.size), np.int64)
        np.add.at(histogram, (rows, bins), 1)
        w_histogram = np.zeros((count, edges.size))
        np.add.at(w_histogram, (rows, bins), w)
        peak_max = self.peak_max.copy()
        np.maximum.at(peak_max, rows, chunk.peak_force)
        ww = (w * w)[:, None]
        return self.merge(SafetyCounts(
            spec=spec, n=np.bincount(rows, minlength=count).astype(np.int64),
            events=_group_sum(rows, x, count, np.int64),
            sums=_group_sum(rows, y, count, float), squares=_group_sum(rows, y * y, count, float),
            peak_max=peak_max, histogram=histogram,
            w=np.bincount(rows, weights=w, minlength=count),
            w2=np.bincount(rows, weights=w * w, minlength=count),
            w_events=_group_sum(rows, w[:, None] * x, count, float),
            w2_events=_group_sum(rows, ww * x, count, float),
            w_sums=_group_sum(rows, w[:, None] * y, count, float),
            w2_sums=_group_sum(rows, ww * y, count, float),
            w2_squares=_group_sum(rows, ww * y * y, count, float),
            w_histogram=w_histogram,
            weighted=chunk.weight is not None))

    def merge(self, other: SafetyCounts) -> SafetyCounts:
        """The accumulator of both streams (e.g. from two devices or processes)."""
        if other.spec != self.spec:
            raise ValueError("merge: the two accumulators count under different specs")
        fields = {f.name: getattr(self, f.name) + getattr(other, f.name)
                  for f in dataclasses.fields(self)
                  if f.name not in ("spec", "peak_max", "weighted")}
        return SafetyCounts(spec=self.spec, peak_max=np.maximum(self.peak_max, other.peak_max),
                            weighted=self.weighted or other.weighted, **fields)

    def _row(self, select: np.ndarray) -> dict[str, Any]:
        """The statistics of the accumulator rows ``select`` (bool (B+1,)) pooled."""
        spec = self.spec
        n = int(self.n[select].sum())
        k = self.events[select].sum(0)
        out: dict[str, Any] = {"n": n}
        if n == 0:
            return out
        lo, hi = clopper_pearson(k, n, spec.confidence)
        out["events"] = {e: {"count": int(k[i]), "fraction": float(k[i] / n),
                             "lo": float(lo[i]), "hi": float(hi[i])}
                         for i, e in enumerate(EVENTS)}
        s, s2 = self.sums[select].sum(0), self.squares[select].sum(0)
        mean = s / n
        out["exposure"] = {q: {"sum": float(s[i]), "mean": float(mean[i]),
                               "std": float(np.sqrt(max(s2[i] / n - mean[i] ** 2, 0.0))),
                               "unit": QUANTITY_UNITS[q]} for i, q in enumerate(QUANTITIES)}
        hist = self.histogram[select].sum(0)
        # P(peak >= edge) for each edge: the tail of the peak-force distribution
        tail = np.cumsum(hist[::-1])[::-1] / n
        out["peak_force"] = {"max": float(self.peak_max[select].max()),
                             "edges": list(spec.peak_edges), "counts": hist.tolist(),
                             "tail": tail.tolist()}
        if self.weighted:
            out["weighted"] = self._weighted_row(select)
        return out

    def _weighted_row(self, select) -> dict[str, Any]:
        """Self-normalised importance-sampling estimates of the pooled rows (module doc)."""
        sw, sw2 = self.w[select].sum(), self.w2[select].sum()
        if sw <= 0:
            return {"sum_weights": float(sw), "ess": 0.0}
        conf = self.spec.confidence
        p = self.w_events[select].sum(0) / sw
        # Σ w² (x - p)² = Σ w² x - 2 p Σ w² x + p² Σ w²  (x² = x)
        se = np.sqrt(np.maximum(self.w2_events[select].sum(0) * (1 - 2 * p) + p * p * sw2,
                                0.0)) / sw
        ess = sw * sw / sw2
        lo, hi = korn_graubard(p, se, ess, conf)
        m = self.w_sums[select].sum(0) / sw
        m_se = np.sqrt(np.maximum(self.w2_squares[select].sum(0)
                                  - 2 * m * self.w2_sums[select].sum(0) + m * m * sw2,
                                  0.0)) / sw
        tail = np.cumsum(self.w_histogram[select].sum(0)[::-1])[::-1] / sw
        return {"sum_weights": float(sw), "ess": float(ess),
                "interval": "Korn-Graubard (Clopper-Pearson at the effective counts), "
                            "approximate",
                "events": {e: {"estimate": float(p[i]), "se": float(se[i]),
                               "lo": float(lo[i]), "hi": float(hi[i])}
                           for i, e in enumerate(EVENTS)},
                "exposure": {q: {"mean": float(m[i]), "se": float(m_se[i]),
                                 "unit": QUANTITY_UNITS[q]} for i, q in enumerate(QUANTITIES)},
                "peak_force_tail": tail.tolist()}

    def pooled(self, parts) -> list[dict]:
        """The statistics pooled per combination of levels of ``parts`` (:func:`pooled`)."""
        return pooled(self.spec, self._row, tuple(parts))

    def result(self) -> dict[str, Any]:
        """JSON-ready statistics: ``overall`` (every scenario), ``groups`` (one entry per
        group of the spec, with its labels) and ``marginals`` (per crossed condition, one
        entry per level, pooled over the other conditions). Each entry: n; per event its
        count, fraction and Clopper–Pearson bounds; per exposure its sum, mean and std; the
        peak-force histogram and tail P(peak >= edge); with weights, ``weighted`` (module
        doc). The event definitions and thresholds are in ``definitions``."""
        spec = self.spec
        return {"confidence": spec.confidence, "definitions": _definitions(spec),
                "overall": self._row(np.ones(spec.size + 1, bool)),
                "groups": [{"labels": dict(zip(spec.parts, lab)) if spec.parts else lab,
                            **self._row(np.arange(spec.size + 1) == b)}
                           for b, lab in enumerate(spec.labels)],
                "marginals": _marginals(spec, self._row)}


def _definitions(spec: SafetySpec) -> dict[str, str]:
    return {"transient": f"peak_force > {spec.transient_limit} N or time_above_transient > 0",
            "quasi_static": f"time_above_quasi_static > {spec.quasi_static_grace} s",
            "sliding": "sliding_time_above_quasi_static > 0 s",
            "bystander": "bystander_collisions > 0",
            "hull": "hull_contact_time > 0 s",
            "frozen": f"frozen_time > {spec.frozen_threshold} s"}


def _marginals(spec: SafetySpec, row) -> dict[str, list]:
    """Per crossed condition, one pooled entry per level (in order of first appearance)."""
    if len(spec.parts) < 2:
        return {}
    return {part: pooled(spec, row, (part,)) for part in spec.parts}


def pooled(spec: SafetySpec, row, parts) -> list[dict]:
    """One entry per combination of levels of the crossed conditions ``parts`` (a subset of
    ``spec.parts``, e.g. ("speed", "impact_angle") for a speed × angle grid), pooled over the
    other conditions; ``row`` is an accumulator's row statistics (``SafetyCounts._row``).
    Combinations in row-major order of ``parts``, levels in order of first appearance."""
    unknown = [p for p in parts if p not in spec.parts]
    if unknown:
        raise ValueError(f"parts {unknown}: not conditions of this spec {list(spec.parts)}")
    index = [spec.parts.index(p) for p in parts]
    levels = [list(dict.fromkeys(lab[j] for lab in spec.labels)) for j in index]
    combos: list[tuple] = [()]
    for lv in levels:
        combos = [c + (v,) for c in combos for v in lv]
    entries = []
    for combo in combos:
        select = np.array([all(lab[j] == v for j, v in zip(index, combo))
                           for lab in spec.labels] + [False])
        entries.append({"labels": dict(zip(parts, combo)), **row(select)})
    return entries


@dataclasses.dataclass(frozen=True)
class PairedCounts:
    """Streaming 2×2 tables of two gain sets A and B run on the same scenarios, per group
    and event, for :func:`paired_difference`. Memory O(B E).

    table: (B+1, E, 4) int64 counts (both, only A, only B, neither) per accumulator row
    (rows as in :class:`SafetyCounts`). Plain sampling only: an importance-weighted paired
    difference is not provided.
    """

    spec: SafetySpec
    table: np.ndarray

    @classmethod
    def empty(cls, spec: SafetySpec) -> PairedCounts:
        return cls(spec, np.zeros((spec.size + 1, len(EVENTS), 4), np.int64))

    def update(self, a: SafetyChunk, b: SafetyChunk) -> PairedCounts:
        """Fold in the same chunk of scenarios run under gain sets A and B."""
        if len(a) != len(b) or not np.array_equal(a.group, b.group):
            raise ValueError("update: chunks a and b must hold the same scenarios "
                             "(same length and groups)")
        if a.weight is not None or b.weight is not None:
            raise ValueError("update: weighted chunks are not supported by PairedCounts")
        xa, xb = a.events(self.spec), b.events(self.spec)
        cell = np.where(xa, np.where(xb, 0, 1), np.where(xb, 2, 3))  # (n, E)
        table = np.zeros_like(self.table)
        np.add.at(table, (a.rows(self.spec)[:, None], np.arange(len(EVENTS))[None], cell), 1)
        return PairedCounts(self.spec, self.table + table)

    def merge(self, other: PairedCounts) -> PairedCounts:
        if other.spec != self.spec:
            raise ValueError("merge: the two accumulators count under different specs")
        return PairedCounts(self.spec, self.table + other.table)

    def _row(self, select) -> dict[str, Any]:
        t = self.table[select].sum(0)  # (E, 4)
        n = int(t[0].sum())
        if n == 0:
            return {"n": 0}
        d, lo, hi = paired_difference(t[:, 0], t[:, 1], t[:, 2], t[:, 3],
                                      self.spec.confidence)
        return {"n": n, "events": {
            e: {"a": float((t[i, 0] + t[i, 1]) / n), "b": float((t[i, 0] + t[i, 2]) / n),
                "difference": float(d[i]), "lo": float(lo[i]), "hi": float(hi[i]),
                "only_a": int(t[i, 1]), "only_b": int(t[i, 2])}
            for i, e in enumerate(EVENTS)}}

    def result(self) -> dict[str, Any]:
        """Like :meth:`SafetyCounts.result`: per event the fractions of A and B, their
        difference A - B with Newcombe's paired interval, and the discordant counts."""
        spec = self.spec
        return {"confidence": spec.confidence,
                "interval": "Newcombe (1998) hybrid score, paired",
                "definitions": _definitions(spec),
                "overall": self._row(np.ones(spec.size + 1, bool)),
                "groups": [{"labels": dict(zip(spec.parts, lab)) if spec.parts else lab,
                            **self._row(np.arange(spec.size + 1) == b)}
                           for b, lab in enumerate(spec.labels)],
                "marginals": _marginals(spec, self._row)}
