"""How many XLA host (CPU) devices a command-line job asks for, before JAX starts.

On a host without accelerators JAX gives one CPU device, and the vmapped chunk then keeps
about one core busy (its `while_loop`s and small kernels run on one thread). Asking for one
host device per core and sharding the runs over them (``protocol.make_runner(devices=n)``,
a ``shard_map``) runs the cores side by side: 256 seeds of ``im-elm-ac-grad`` 34.9 s on 2 host
devices against 56.4 s on one, on the 2-core development machine. It changes no result:
run i is bit-identical on any device count (``protocol.PAD_MULTIPLE``).

The device count of the CPU backend is fixed when JAX initialises its backends, so
:func:`use_host_cores` must run before the first JAX operation; afterwards, or when the
user chose a count (``JAX_NUM_CPU_DEVICES``, ``XLA_FLAGS=--xla_force_host_platform_device_count``),
it changes nothing. On a GPU host it only sizes the (unused) CPU backend.
"""

from __future__ import annotations

import os

#: below this many runs per device, splitting a batch over more devices is not worth its
#: padding (each device's batch is padded to ``protocol.PAD_MULTIPLE`` runs)
MIN_RUNS_PER_DEVICE = 32


def available_cores() -> int:
    """The cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def user_chose_count() -> bool:
    return ("JAX_NUM_CPU_DEVICES" in os.environ
            or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""))


def backends_started() -> bool:
    try:  # no public API says whether the backends are up
        from jax._src import xla_bridge

        return xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # moved in another JAX: use_host_cores still
        return False  # refuses, as JAX raises for a count set after the backends started


def host_device_count(n_runs: int | None = None, requested: int | None = None) -> int:
    """The host device count to ask for: ``requested`` if given, else one per available
    core, but no more than ``n_runs // MIN_RUNS_PER_DEVICE`` (at least 1)."""
    if requested is not None:
        return max(1, int(requested))
    n = available_cores()
    if n_runs is not None:
        n = min(n, max(1, n_runs // MIN_RUNS_PER_DEVICE))
    return max(1, n)


def use_host_cores(n_runs: int | None = None, requested: int | None = None) -> int | None:
    """Asks JAX for :func:`host_device_count` CPU devices, if it still can and the user has
    not chosen. Returns the count asked for, or None when nothing was changed."""
    if user_chose_count() or backends_started():
        return None
    n = host_device_count(n_runs, requested)
    if n > 1:
        import jax

        try:
            jax.config.update("jax_num_cpu_devices", n)
        except RuntimeError:  # the backends started after all
            return None
    return n
