"""What a compiled simulation costs per scenario-control-step, from XLA's own accounting, and
the device's roofline bound from it (``bench_sim.py --roofline``).

XLA's cost analysis (``compiled.cost_analysis()``: flops, transcendentals, bytes accessed)
counts the body of a ``while`` loop ONCE, whatever its trip count (checked at run time by
:func:`while_accounting` on a toy loop of the same backend, so a backend that multiplies by
the trip count is handled too). The simulation loops over the T control periods in chunks of
:data:`jaxslide.simulate.NOISE_CHUNK` (an outer loop over the chunks, each drawing its sensor
noise and running an inner loop over its periods; a remainder chunk after it), all in the
``jax.named_scope`` :data:`HORIZON_SCOPE`; the physics sub-steps are a nested loop where they
are rolled (the gradient with remat), the CPU's sequential sub-batches an outer one
(``lax.map``), and the gradient's backward pass has loops of its own. So the whole-executable
numbers are those of roughly one control period plus the set-up, and cannot be divided by
N × T.

This module reads the loops from the optimised HLO (``compiled.as_text()``; each ``while``
carries XLA's ``known_trip_count``), costs each loop body on its own (the body computation
made the entry of a module of its own and handed to the same backend's cost analysis,
``hlo_module_cost_analysis``), and expands the counts: a computation's expanded cost is its
own cost plus, for each loop in it, trip count × the body's expanded cost. Dividing the
entry's expanded cost by N × T (N the scenarios per device's program, T control periods)
gives the cost per scenario-step, the set-up and the metrics' finalisation amortised over
the horizon (``per_step``); the loops over the horizon alone (the outermost loops of the
scope, found by their ``op_name`` metadata) give ``loop_per_step``, which does not depend on
the horizon (``tests/test_bench_sim_roofline.py`` checks 256 periods against 512).

Kernels: the instructions of a loop body that launch work on the device (fusions, custom
calls, copies and any other unfused operation; not parameters, tuples, tuple elements,
constants, bitcasts), nested loops counted trip-count times, the loop's condition once per
trip. Per control period of the whole batch: the horizon loops' kernels times their trips
and the outer loops' trips (the CPU sub-batches), summed over every such loop (forward and
backward pass), over T.
The measured time per control period divided by that count is the time per kernel launch
the run achieved: a few microseconds on a GPU means the loop is launch-bound, not
bandwidth-bound.
"""

from __future__ import annotations

import functools
import re
from collections import Counter

import jax
import jax.numpy as jnp

#: Peak HBM bandwidth [B/s] and FP32 (non-tensor-core) flop rate [flop/s] per device, picked
#: by a substring of ``jax.devices()[0].device_kind`` (first match wins: PCIe before the
#: generic H100). Sources: NVIDIA's data sheets: "NVIDIA H100 Tensor Core GPU" (H100 SXM:
#: 3.35 TB/s, FP32 67 TFLOPS; H100 PCIe: 2.0 TB/s, 51 TFLOPS) and "NVIDIA H200 Tensor Core
#: GPU" (4.8 TB/s, FP32 67 TFLOPS), nvidia.com/en-us/data-center/h100 and /h200.
DEVICE_PEAKS = (
    ("H200", 4.8e12, 6.7e13, "NVIDIA H200 data sheet"),
    ("H100 PCIe", 2.0e12, 5.1e13, "NVIDIA H100 data sheet (PCIe)"),
    ("H100", 3.35e12, 6.7e13, "NVIDIA H100 data sheet (SXM)"),
)

#: Opcodes that launch no work of their own (aliases, tuple plumbing, compile-time values);
#: ``while``, ``call`` and ``conditional`` are counted through the computations they run.
NON_KERNEL_OPCODES = frozenset({
    "parameter", "get-tuple-element", "tuple", "constant", "bitcast", "after-all",
    "opt-barrier", "add-dependency", "domain", "partition-id", "replica-id", "iota-free",
    "while", "call", "conditional", "copy-done", "async-done", "all-reduce-done",
    "collective-permute-done", "send-done", "recv-done",
})

#: The cost-analysis keys reported (XLA's names).
COST_KEYS = ("flops", "transcendentals", "bytes accessed")

_COMPUTATION = re.compile(r"^(ENTRY )?%?([^\s(]+) \(.*\{$")
_OPCODE = re.compile(r"^\s*(?:ROOT )?%?[^\s=]+ = (?:\((?:[^()]|\([^()]*\))*\)|\S+) "
                     r"([a-z][a-z0-9\-]*)\(")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')
_BODY = re.compile(r"\bbody=%?([^\s,}]+)")
_CONDITION = re.compile(r"\bcondition=%?([^\s,}]+)")
_OP_NAME = re.compile(r'op_name="([^"]*)"')
#: The simulation's name of its loops over the horizon (jaxslide.simulate.HORIZON_SCOPE).
HORIZON_SCOPE = "horizon"
_CALLED = re.compile(r"\b(?:calls|to_apply|body|condition)=%?([^\s,}]+)")
_BRANCHES = re.compile(r"\bbranch_computations=\{([^}]*)\}")


class HloModuleText:
    """The computations of an optimised HLO module's text (``compiled.as_text()``): name ->
    lines, in the text's order (callees before callers), the preamble (header and stack
    frame tables) and the entry's name."""

    def __init__(self, text: str):
        self.preamble: list[str] = []
        self.computations: dict[str, list[str]] = {}
        self.entry = None
        current = None
        for line in text.splitlines():
            if current is None:
                m = _COMPUTATION.match(line)
                if m:
                    current = m.group(2)
                    self.computations[current] = [line]
                    if m.group(1):
                        self.entry = current
                elif not self.computations:
                    self.preamble.append(line)
            else:
                self.computations[current].append(line)
                if line == "}":
                    current = None
        if self.entry is None:
            raise ValueError("HLO text without an ENTRY computation")

    def instructions(self, name: str) -> list[str]:
        return self.computations[name][1:-1]

    def called(self, name: str) -> set[str]:
        """The computations ``name`` calls directly (fused computations, loop bodies and
        conditions, reducers, branches)."""
        out = set()
        for line in self.instructions(name):
            out.update(_CALLED.findall(line))
            for group in _BRANCHES.findall(line):
                out.update(x.strip().lstrip("%") for x in group.split(","))
        return out & set(self.computations)

    def loops(self, name: str, with_lines: bool = False) -> list[tuple]:
        """(body, condition, trip count) of each ``while`` in ``name`` and in the
        computations it calls through ``call``/``conditional`` (with ``with_lines``, the
        instruction's line as a fourth element); a loop without a known trip count raises
        (its cost cannot be expanded)."""
        out = []
        for line in self.instructions(name):
            op = opcode(line)
            if op == "while":
                trip = _TRIP.search(line)
                if trip is None:
                    raise ValueError(f"while loop without known_trip_count in {name}: "
                                     f"{line.strip()[:120]}")
                out.append((_BODY.search(line).group(1), _CONDITION.search(line).group(1),
                            int(trip.group(1))) + ((line,) if with_lines else ()))
            elif op in ("call", "conditional"):
                for callee in self.called_by_line(line):
                    out.extend(self.loops(callee, with_lines))
        return out

    def called_by_line(self, line: str) -> list[str]:
        names = list(_CALLED.findall(line))
        for group in _BRANCHES.findall(line):
            names.extend(x.strip().lstrip("%") for x in group.split(","))
        return [n for n in names if n in self.computations]

    def module_text(self, name: str) -> str:
        """A module whose entry is ``name``, with every computation it reaches."""
        reach, todo = set(), [name]
        while todo:
            c = todo.pop()
            if c not in reach:
                reach.add(c)
                todo.extend(self.called(c))
        lines = [f"HloModule extracted_{name.replace('.', '_')}", *self.preamble[1:]]
        for c, body in self.computations.items():
            if c in reach and c != name:
                lines.extend([body[0].removeprefix("ENTRY "), *body[1:], ""])
        head = self.computations[name][0].removeprefix("ENTRY ")
        lines.extend(["ENTRY " + head, *self.computations[name][1:]])
        return "\n".join(lines) + "\n"


def opcode(line: str):
    m = _OPCODE.match(line)
    return None if m is None else m.group(1)


def _client():
    return jax.devices()[0].client


def _cost_of_text(text: str) -> dict:
    from jax._src.lib import _jax
    from jaxlib import _hlo

    module = _hlo.hlo_module_from_text(text)
    cost = _jax.hlo_module_cost_analysis(_client(), module)
    return {k: float(cost.get(k, 0.0)) for k in COST_KEYS}


@functools.lru_cache(maxsize=None)
def while_accounting() -> str:
    """How this backend's cost analysis counts a ``while`` body: ``"once"`` or
    ``"trip_count"`` (times its known trip count), from a toy loop of 3 and of 6 trips
    costed through the same extraction path as the simulation's."""
    def toy(n):
        def f(x):
            return jax.lax.fori_loop(0, n, lambda i, c: jnp.sin(c) * 1.5 + c, x)
        text = jax.jit(f).lower(jnp.ones(1024, jnp.float32)).compile().as_text()
        module = HloModuleText(text)
        return _cost_of_text(module.module_text(module.entry))["flops"]

    three, six = toy(3), toy(6)
    if abs(six - three) <= 1e-6 * three:
        return "once"
    if abs(six - 2 * three) <= 0.05 * six:
        return "trip_count"
    raise ValueError(f"cost analysis of a while loop is neither per body nor per trip: "
                     f"{three} flops for 3 trips, {six} for 6")


class ExpandedCost:
    """The cost of an optimised module with every loop counted trip-count times."""

    def __init__(self, text: str, control_trips: int | None = None):
        self.module = HloModuleText(text)
        self.control_trips = control_trips
        self.accounting = while_accounting()
        self._xla: dict[str, dict] = {}
        self._expanded: dict[str, dict] = {}
        self._kernels: dict[str, Counter] = {}

    def xla_cost(self, name: str) -> dict:
        """XLA's cost of computation ``name`` as an entry (its loops as XLA counts them)."""
        if name not in self._xla:
            self._xla[name] = _cost_of_text(self.module.module_text(name))
        return self._xla[name]

    def expanded(self, name: str) -> dict:
        """Cost of one run of ``name`` with each loop in it run its trip count."""
        if name in self._expanded:
            return self._expanded[name]
        out = dict(self.xla_cost(name))
        if self.accounting == "once":
            for body, cond, trip in self.module.loops(name):
                inner, once = self.expanded(body), self.xla_cost(body)
                cond_cost = self.xla_cost(cond)
                for k in COST_KEYS:
                    out[k] += trip * inner[k] - once[k] + trip * cond_cost[k]
        self._expanded[name] = out
        return out

    def kernels(self, name: str) -> Counter:
        """Kernel launches of one run of ``name``, by opcode (fusion, custom-call, ...)."""
        if name in self._kernels:
            return self._kernels[name]
        out = Counter()
        for line in self.module.instructions(name):
            op = opcode(line)
            if op is not None and op not in NON_KERNEL_OPCODES:
                out[op] += 1
            elif op in ("call", "conditional"):
                for callee in self.module.called_by_line(line):
                    for k, v in self.kernels(callee).items():
                        out[k] += v
        for body, cond, trip in self.module.loops(name):
            for k, v in (self.kernels(body) + self.kernels(cond)).items():
                out[k] += trip * v
        self._kernels[name] = out
        return out

    def control_loops(self, name=None, multiplier: int = 1) -> list[tuple[str, str, int]]:
        """(body, condition, runs): the outermost loops over the control periods reached from
        ``name`` (default the entry), with how many times each runs per call (the product of
        the trips of the loops around it, e.g. the CPU's sub-batches); not looking inside
        one. They are the ``while`` loops of the simulation's ``jax.named_scope``
        (:data:`jaxslide.simulate.HORIZON_SCOPE`, found in the instructions' metadata), or
        with ``control_trips`` given, the loops of that many trips (programs without the
        scope)."""
        name = self.module.entry if name is None else name
        out = []
        for body, cond, trip, line in self.module.loops(name, with_lines=True):
            if (self.control_trips is None and is_horizon_loop(line)) or trip == self.control_trips:
                out.append((body, cond, multiplier))
            else:
                out.extend(self.control_loops(body, multiplier * trip))
        return out


def is_horizon_loop(line: str) -> bool:
    """Whether a ``while`` instruction is a loop of :data:`jaxslide.simulate.HORIZON_SCOPE`:
    its ``op_name`` ends in ``.../horizon/while`` (the scope possibly wrapped by
    transformations, as ``vmap(horizon)``)."""
    m = _OP_NAME.search(line)
    if m is None:
        return False
    parts = m.group(1).split("/")
    return (len(parts) >= 2 and parts[-1] == "while"
            and re.fullmatch(rf"(?:[\w]+\()*{HORIZON_SCOPE}\)*", parts[-2]) is not None)


def device_peaks(bandwidth: float | None = None, flops: float | None = None) -> dict:
    """The device's peak bandwidth [B/s] and FP32 flop rate [flop/s]: the flags' values where
    given, else :data:`DEVICE_PEAKS` by ``device_kind``; None for a device not in the table
    (the CPU)."""
    kind = jax.devices()[0].device_kind
    found = next(((bw, fl, src) for key, bw, fl, src in DEVICE_PEAKS if key in kind), None)
    out = {"device_kind": kind, "bandwidth_bytes_per_s": None, "flops_per_s": None,
           "source": "unknown"}
    if found is not None:
        out.update(bandwidth_bytes_per_s=found[0], flops_per_s=found[1], source=found[2])
    if bandwidth is not None:
        out.update(bandwidth_bytes_per_s=bandwidth, source="--peak-bandwidth/--peak-flops")
    if flops is not None:
        out.update(flops_per_s=flops, source="--peak-bandwidth/--peak-flops")
    return out


def roofline(compiled, batch: int, control_steps: int, seconds: float, peaks: dict,
             devices: int = 1) -> dict:
    """Cost per scenario-control-step of ``compiled`` (a batch of ``batch`` scenarios over
    ``control_steps`` periods split over ``devices`` devices, timed at ``seconds`` per call),
    its kernels per control period, the roofline bound of ``peaks`` (per device, times
    ``devices``) and the fraction of it the timed throughput reaches.

    Keys: ``per_step`` (the whole call / (batch × control_steps): flops, transcendentals,
    bytes accessed), ``loop_per_step`` (the control-period loops only), ``xla_whole``
    (``compiled.cost_analysis()`` as XLA reports it: loop bodies once), ``kernels_per_period``
    (per control period of the whole batch) and ``kernels_by_opcode``,
    ``seconds_per_period``, ``seconds_per_kernel``, ``bound_steps_per_s`` (min of the
    bandwidth and the flop bound; None without peaks), ``bound_by`` and ``fraction_of_bound``.
    """
    cost = ExpandedCost(compiled.as_text())
    entry = cost.module.entry
    scenario_steps = batch * control_steps / devices  # one device's program
    whole = cost.expanded(entry)
    loops = cost.control_loops()
    if not loops:
        raise ValueError(f"no loop of the simulation's {HORIZON_SCOPE!r} scope (the control "
                         f"periods) in the compiled module")
    trips = {b: t for name in cost.module.computations for b, _, t in cost.module.loops(name)}
    loop_total = {k: 0.0 for k in COST_KEYS}
    kernels = Counter()
    for body, cond, runs in loops:
        # runs × trips: every trip of every horizon loop (the chunks of periods, the
        # remainder), over all of which the T control periods are spread.
        inner, cond_cost = cost.expanded(body), cost.xla_cost(cond)
        n = runs * trips[body]
        for k in COST_KEYS:
            loop_total[k] += n * (inner[k] + cond_cost[k])
        for k, v in (cost.kernels(body) + cost.kernels(cond)).items():
            kernels[k] += n * v
    # Per control period of the whole batch (forward and backward pass together).
    kernels = Counter({k: v / control_steps for k, v in kernels.items()})
    xla = compiled.cost_analysis()
    xla = xla[0] if isinstance(xla, (list, tuple)) else xla
    per_step = {k: whole[k] / scenario_steps for k in COST_KEYS}
    loop_per_step = {k: loop_total[k] / scenario_steps for k in COST_KEYS}
    n_kernels = sum(kernels.values())
    steps_per_s = batch * control_steps / seconds
    out = {
        "while_accounting": cost.accounting,
        "control_loops": len(loops),
        "per_step": per_step,
        "loop_per_step": loop_per_step,
        "xla_whole": {k: float(xla.get(k, 0.0)) for k in COST_KEYS},
        "kernels_per_period": n_kernels,
        "kernels_by_opcode": dict(kernels.most_common()),
        "seconds_per_period": seconds / control_steps,
        "seconds_per_kernel": seconds / control_steps / n_kernels if n_kernels else None,
        "steps_per_s": steps_per_s,
        "bound_steps_per_s": None, "bandwidth_bound_steps_per_s": None,
        "flop_bound_steps_per_s": None, "bound_by": None, "fraction_of_bound": None,
    }
    bw, fl = peaks.get("bandwidth_bytes_per_s"), peaks.get("flops_per_s")
    bounds = {}
    if bw and per_step["bytes accessed"] > 0:
        bounds["bandwidth"] = out["bandwidth_bound_steps_per_s"] = (
            devices * bw / per_step["bytes accessed"])
    if fl and per_step["flops"] > 0:
        bounds["flops"] = out["flop_bound_steps_per_s"] = devices * fl / per_step["flops"]
    if bounds:
        out["bound_by"] = min(bounds, key=bounds.get)
        out["bound_steps_per_s"] = bounds[out["bound_by"]]
        out["fraction_of_bound"] = steps_per_s / out["bound_steps_per_s"]
    return out
