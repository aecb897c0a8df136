"""Pins JAX to one CPU device for the test session.

The command-line jobs split a CPU-only host into one XLA device per core before JAX starts
(``imqelm_jax/host.py``). In the test process that would depend on which test happens to
start JAX first; results do not depend on the device count, but batch sizes and compiled
programs that tests look at do. Tests that want several devices start a subprocess with
their own ``JAX_NUM_CPU_DEVICES``."""

import os

import pytest

os.environ.setdefault("JAX_NUM_CPU_DEVICES", "1")


@pytest.fixture
def unpinned_env():
    """``make(**extra)``: the environment for a fresh JAX process on CPU that chooses its
    own device count (this file's pin and any ``XLA_FLAGS`` left out), plus ``extra``."""

    def make(**extra) -> dict:
        env = {k: v for k, v in os.environ.items()
               if k not in ("JAX_NUM_CPU_DEVICES", "XLA_FLAGS")}
        return {**env, "JAX_PLATFORMS": "cpu", **extra}

    return make


class _FullDisk:
    """A file whose writes store a few bytes, then fail as on a full disk."""

    def __init__(self, f):
        self._f = f

    def write(self, data):
        import errno

        self._f.write(data[:3])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()


@pytest.fixture
def full_disk(monkeypatch):
    """``fill(match, nth=1)``: from the ``nth`` file opened for writing whose path contains
    ``match`` on, writes hit a full disk (ENOSPC) after a few bytes, as on a real one.
    Patches ``builtins.open``, which the output writers (``imqelm_jax.outputs``) and orbax's
    metadata writes go through; ``fill(None)`` lifts it, as freeing space would."""
    import builtins

    real = builtins.open
    state = {"match": None, "nth": 1, "seen": 0, "hit": []}

    def fake(file, mode="r", *args, **kwargs):
        f = real(file, mode, *args, **kwargs)
        m = state["match"]
        if m is None or not isinstance(file, (str, os.PathLike)) or m not in os.fspath(file) \
                or not any(c in mode for c in "wax+"):
            return f
        state["seen"] += 1
        if state["seen"] < state["nth"]:
            return f
        state["hit"].append(os.fspath(file))
        return _FullDisk(f)

    def fill(match, nth: int = 1):
        state.update(match=match, nth=nth, seen=0)
        return state["hit"]

    monkeypatch.setattr(builtins, "open", fake)
    return fill
