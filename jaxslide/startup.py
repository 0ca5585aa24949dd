"""Process-wide JAX settings made before any work: every CPU core as a device, and the
persistent compilation cache.

The ``jaxslide`` program calls :func:`configure` with its global options right after reading
its command line, before JAX runs anything. A Python user gets the same with one call right
after the imports, before the first JAX operation::

    import jaxslide.startup
    jaxslide.startup.configure()      # one CPU device per core, the cache in ~/.cache/jaxslide

**CPU devices.** XLA:CPU is one device unless told otherwise, and one device runs the
simulation's loop on one core. Split into one device per core, the scenario batch is split
over them (:mod:`jaxslide.sharding`) and the cores run their parts in parallel: about twice
the throughput on a 2-core machine (README, "Benchmarks"). The count is

- ``cpu_devices`` given to :func:`configure` (the CLI's ``--cpu-devices``), else
- the environment variable ``JAXSLIDE_CPU_DEVICES``, else
- ``"auto"``: the cores this process may run on (``os.sched_getaffinity``).

``1`` turns it off. Set by other means first (``XLA_FLAGS=--xla_force_host_platform_device_count``
or ``JAX_NUM_CPU_DEVICES``), JAX's own setting wins. The count only splits the host CPU; GPU
runs are unchanged (the GPUs are the default devices there). Results per scenario are those of
one device up to float rounding (the sub-batches differ in size, see
:func:`jaxslide.simulate.simulate`).

**Compilation cache.** JAX's persistent cache keeps each compiled program on disk, so a
second run of the same command skips XLA's compilation (seconds to tens of seconds per
program: the tuner compiles its gradient, its evaluation and its screen). The folder is

- ``cache_dir`` given to :func:`configure` (the CLI's ``--compile-cache DIR|off``), else
- ``JAXSLIDE_COMPILE_CACHE`` (a folder, or ``off``), else
- JAX's own ``JAX_COMPILATION_CACHE_DIR`` if set (then left as JAX configured it), else
- ``$XDG_CACHE_HOME/jaxslide/xla`` (``~/.cache/jaxslide/xla``).

Entries are keyed by the program, the JAX version and the device, so a stale entry is never
used; the folder can be deleted at any time. It is capped at :data:`CACHE_MAX_BYTES` (JAX
evicts the least recently used entries); programs that compile in under JAX's threshold
(1 s) are not stored.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Environment variables read by :func:`configure` (the CLI flags override them).
CPU_DEVICES_ENV = "JAXSLIDE_CPU_DEVICES"
CACHE_ENV = "JAXSLIDE_COMPILE_CACHE"
#: The value that turns the cache off.
OFF = "off"
#: The value that asks for one CPU device per core.
AUTO = "auto"
#: Largest size of the compilation cache folder [bytes] before JAX evicts old entries.
CACHE_MAX_BYTES = 4 * 2**30
#: Largest CPU device count accepted (a sanity bound on a typo, far above any host's cores).
MAX_CPU_DEVICES = 1024


def host_cores() -> int:
    """The CPU cores this process may run on (its affinity mask; ``os.cpu_count()`` where the
    OS has none)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def parse_cpu_devices(value, source: str = "--cpu-devices") -> int:
    """``"auto"`` → :func:`host_cores`; an integer 1 … :data:`MAX_CPU_DEVICES` → itself. The
    error names ``source`` (the flag or the environment variable), the value and what is
    allowed."""
    text = str(value).strip().lower()
    if text == AUTO:
        return host_cores()
    try:
        count = int(text)
    except ValueError:
        count = None
    if count is None or not 1 <= count <= MAX_CPU_DEVICES:
        raise ValueError(f"{source} = {value!r}: expected 'auto' (one device per core) or an "
                         f"integer from 1 to {MAX_CPU_DEVICES} (1: no split)")
    return count


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/jaxslide/xla``, with ``~/.cache`` where XDG_CACHE_HOME is unset."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "jaxslide" / "xla"


def _cpu_count_set_elsewhere() -> bool:
    return ("xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
            or "JAX_NUM_CPU_DEVICES" in os.environ)


def set_cpu_devices(count: int) -> bool:
    """Split the host CPU into ``count`` XLA devices; returns whether it was applied.

    Not applied (False) where JAX's backends already started (a JAX operation ran: the count is
    fixed for the life of the process) or where the count was set through ``XLA_FLAGS`` or
    ``JAX_NUM_CPU_DEVICES``, which are left to win."""
    import jax

    if _cpu_count_set_elsewhere():
        return False
    try:
        jax.config.update("jax_num_cpu_devices", int(count))
    except RuntimeError:  # JAX's own check: its backends have started
        return False
    return True


def set_compile_cache(directory) -> Path | None:
    """Turn JAX's persistent compilation cache on in ``directory`` (created), or off with
    ``None``; returns the folder in use. Takes effect for programs compiled afterwards."""
    import jax

    if directory is None:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = Path(directory).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"compilation cache folder {str(path)!r} cannot be created: {e} "
                         f"(choose another with --compile-cache DIR or {CACHE_ENV}=DIR, or "
                         f"turn it off with '{OFF}')") from e
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return path


def configure(cpu_devices=None, cache_dir=None) -> dict:
    """Apply both settings (module docstring); ``None`` takes the environment's or the
    default. ``cache_dir``: a folder or ``"off"``. Returns what is in effect:
    ``{"cpu_devices": int | None (not applied: already fixed), "compile_cache": str | None}``.

    Bad values raise ValueError naming the flag or variable, before any work."""
    if cpu_devices is None:
        source, cpu_devices = CPU_DEVICES_ENV, os.environ.get(CPU_DEVICES_ENV, AUTO)
    else:
        source = "--cpu-devices"
    count = parse_cpu_devices(cpu_devices, source)
    if cache_dir is None and CACHE_ENV in os.environ:
        cache_dir = os.environ[CACHE_ENV]
    if cache_dir is None and os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        cache = os.environ["JAX_COMPILATION_CACHE_DIR"]  # JAX's own setting, as JAX made it
    elif str(cache_dir).strip().lower() == OFF:
        cache = set_compile_cache(None)
    else:
        cache = set_compile_cache(default_cache_dir() if cache_dir is None else cache_dir)
    applied = set_cpu_devices(count)
    return {"cpu_devices": count if applied else None,
            "compile_cache": None if cache is None else str(cache)}


def device_summary() -> dict:
    """What the batch ran on, for a run's record: the default backend's platform, device kind
    and device count (with the CPU split, the count is the number of parts)."""
    import jax

    return {"platform": jax.default_backend(), "device_kind": jax.devices()[0].device_kind,
            "device_count": jax.device_count()}
