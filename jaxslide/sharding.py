"""The scenario batch across devices and hosts (``jax.sharding``).

:func:`jaxslide.simulate.simulate` splits its batch over the ``"scenarios"`` axis of a
device mesh: each device simulates N / D scenarios (D devices) with the single-device code
(on the CPU backend in its own sequential sub-batches, see
:data:`jaxslide.simulate.CPU_MAX_REDUCE_ELEMENTS`), the parameters are replicated, and the
results stay sharded along the batch. The mesh is :func:`simulation_mesh`: the context mesh
(``jax.set_mesh``) if it has a ``"scenarios"`` axis, else :func:`batch_mesh`, a 1-D mesh over
every device (``jax.devices()``). With one device nothing changes: no shard_map, no collective,
the code and the results of the plain single-device ``simulate``.

Putting the batch on the mesh beforehand with :func:`shard_scenarios` (or, over several
hosts, :func:`global_scenarios`) saves the scatter from one device at every call::

    from jaxslide.sharding import shard_scenarios
    scenarios = shard_scenarios(generate_scenarios(ScenarioConfig(count=4096)))
    result = simulate(params, scenarios, config)   # metrics: (4096,), sharded over D

A batch size N that is not a multiple of D is simulated all the same and ``simulate``
returns exactly N results: :func:`shard_scenarios` then puts a copy of the whole batch on
each device (it cannot be split evenly), ``simulate`` pads it with copies of scenario 0 to
the next multiple of D, gives each device its slice and drops the padding's results (which
are then replicated rather than sharded). A multiple of D wastes no device time.

The CPU backend has one device unless JAX is told otherwise before its first operation. The
``jaxslide`` program splits it into one device per core by default; from Python::

    import jaxslide.startup
    jaxslide.startup.configure()     # or configure(cpu_devices=2); see jaxslide.startup

(or ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` in the environment). XLA:CPU then runs each device's program on its own thread, so the batch's two halves run
in parallel on two cores: about twice the throughput on the 2-core CI machine when its
second core is idle (README, "Several devices and hosts").

To simulate on some devices only, set the mesh: ``with jax.set_mesh(batch_mesh(devices)):``
around the calls (and :func:`shard_scenarios` onto the same mesh). Inputs committed to one
device (``jax.device_put(x, device)``) cannot be mixed with a mesh of several devices: jit
raises "incompatible devices"; use :func:`shard_scenarios` or uncommitted arrays instead.

Several hosts (``jax.distributed``)
-----------------------------------
Each host runs the same program; every process sees the devices of all hosts in
``jax.devices()``, so :func:`batch_mesh` is the global mesh, and ``simulate`` (inside a
jitted loss, ``jax.grad`` included) runs unchanged on the global batch::

    import jax
    jax.distributed.initialize()     # coordinator address, process count and id from the
                                     # cluster environment (SLURM, TPU pods, ...) or arguments
    from jaxslide.sharding import batch_mesh, global_scenarios
    mesh = batch_mesh()              # all devices of all processes
    local = generate_scenarios(dataclasses.replace(
        config, count=config.count // jax.process_count(),
        seed=config.seed + jax.process_index()))   # this process's slice of the batch
    scenarios = global_scenarios(local, mesh)      # one global (N,) batch, not gathered
    metrics = simulate(params, scenarios, sim).metrics
    loss = metrics.peak_force.mean()               # a global reduction: same value on every host

Each process must contribute the same number of scenarios, a multiple of its local device
count; the global batch is the processes' slices in the mesh's device order (process order
for :func:`batch_mesh`). Every process must make the same calls with the same parameters
(as for any multi-process jit). Results are
global arrays: reduce them inside jit, or read this process's part through
``x.addressable_shards``; ``np.asarray(x)`` of a batch spread over hosts fails. Plain NumPy
or unsharded inputs would be taken as the same data on every process: give each process's
own scenarios only through :func:`global_scenarios`. (Tested in a single process only.)
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

#: Name of the mesh axis the scenario batch is split over.
BATCH_AXIS = "scenarios"


def batch_mesh(devices=None) -> Mesh:
    """1-D mesh with axis ``"scenarios"`` over ``devices`` (default ``jax.devices()``: every
    local device, and with ``jax.distributed`` every device of every process).

    The axis type is ``Auto``: arrays on the mesh behave as ordinary arrays in user code
    (sorting, slicing and indexing the batch work; XLA moves data where needed).
    """
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("batch_mesh: no devices given")
    return Mesh(np.asarray(devices, dtype=object), (BATCH_AXIS,), axis_types=(AxisType.Auto,))


def simulation_mesh():
    """The mesh ``simulate`` splits its batch over: the context mesh (``jax.set_mesh``) if it
    has a ``"scenarios"`` axis, else :func:`batch_mesh` over all devices. Inside jit the
    context mesh is abstract (``jax.sharding.AbstractMesh``), which is all shard_map needs."""
    context = jax.sharding.get_abstract_mesh()
    if not context.empty and BATCH_AXIS in context.axis_names:
        try:  # outside jit the concrete mesh, which device_put needs
            concrete = jax.sharding.get_mesh()
        except ValueError:  # inside jit
            return context
        return context if concrete.empty else concrete
    return batch_mesh()


def batch_devices(mesh) -> int:
    """D: how many parts the batch is split into on ``mesh``."""
    return int(mesh.shape[BATCH_AXIS])


def _batch_size(tree) -> int:
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree_util.tree_leaves(tree)}
    if len(sizes) != 1 or None in sizes:
        raise ValueError(f"expected every leaf to have the same leading batch axis (N, ...); "
                         f"got leading sizes {sorted(sizes, key=str)}")
    return sizes.pop()


def shard_scenarios(scenarios, mesh=None):
    """Put a batch (every leaf (N, ...); e.g. :class:`~jaxslide.model.scenarios.Scenarios`)
    on ``mesh`` (default :func:`simulation_mesh`), split along N over the ``"scenarios"``
    axis: each of the D devices holds N / D scenarios.

    If N is not a multiple of D the batch cannot be split evenly and each device gets a copy
    of all of it; ``simulate`` then pads and splits it itself and still returns N results.
    With one device the batch is returned as it is.
    """
    mesh = simulation_mesh() if mesh is None else mesh
    d = batch_devices(mesh)
    if d == 1:
        return scenarios
    spec = PartitionSpec(BATCH_AXIS) if _batch_size(scenarios) % d == 0 else PartitionSpec()
    return jax.device_put(scenarios, NamedSharding(mesh, spec))


def replicate(tree, mesh=None):
    """A copy of ``tree`` (e.g. :class:`~jaxslide.simulate.SimParams`) on every device of
    ``mesh`` (default :func:`simulation_mesh`); unchanged with one device.

    ``simulate`` replicates its parameters itself; this only saves the copy at each call,
    and is needed for parameters that were committed to one device."""
    mesh = simulation_mesh() if mesh is None else mesh
    if mesh.size == 1:
        return tree
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def global_scenarios(local_scenarios, mesh=None):
    """The global batch of a multi-process run, built from this process's scenarios
    (``jax.make_array_from_process_local_data``): every leaf becomes one (N, ...) array
    split over the ``"scenarios"`` axis of ``mesh`` (default :func:`simulation_mesh`), with
    N the sum of the processes' counts and this process's scenarios on its own devices.

    Each process gives the same count, a multiple of its number of devices in the mesh.
    In a single process this equals :func:`shard_scenarios` for such a count (the only case
    tested here). With a mesh of one device the batch is returned as it is.
    """
    mesh = simulation_mesh() if mesh is None else mesh
    if mesh.size == 1:
        return local_scenarios
    n = _batch_size(local_scenarios)
    local_devices = sum(1 for dev in mesh.devices.flat if dev.process_index == jax.process_index())
    if local_devices == 0 or n % local_devices:
        raise ValueError(f"global_scenarios: this process (index {jax.process_index()}) gives "
                         f"{n} scenarios for its {local_devices} device(s) in the mesh; give a "
                         f"multiple of {max(local_devices, 1)}")
    sharding = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    return jax.tree_util.tree_map(
        lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)),
        local_scenarios)
