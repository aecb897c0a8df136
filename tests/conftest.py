"""Pins JAX to one CPU device for the test session.

The command-line jobs split a CPU-only host into one XLA device per core before JAX starts
(``imqelm_jax/host.py``). In the test process that would depend on which test happens to
start JAX first; results do not depend on the device count, but batch sizes and compiled
programs that tests look at do. Tests that want several devices start a subprocess with
their own ``JAX_NUM_CPU_DEVICES``.

It also gives the suite a persistent XLA compilation cache (``JAX_COMPILATION_CACHE_DIR``,
by default a folder of the system's temporary directory; set it to choose another). Most of
the suite's time is XLA compiling the same few chunk programs again: the sweeps that a
resume test runs twice, the test of each batch size, the command-line jobs the tests start
as subprocesses (they inherit the setting). A cached program is the same executable, so no
result changes; the cache's key is the program, the compile options and the JAX version,
so a stale entry is never used. The command-line jobs themselves use no cache unless the
user sets one (the speed benchmarks time them cold)."""

import os
import sys
import tempfile
from pathlib import Path

import pytest

os.environ.setdefault("JAX_NUM_CPU_DEVICES", "1")
_CACHE = Path(tempfile.gettempdir()) / f"imqelm_jax_tests_xla_cache_{os.getuid()}"
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_CACHE))
# the chunk programs take seconds; the many tiny programs are cheaper to compile than to store
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
if "jax" in sys.modules:  # imported before this file (a plugin): the settings by hand
    import jax

    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs",
                      float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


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


def _synthetic_transitions(cfg, n, seed=0, dtype=None):
    """``n`` transitions near the upright, in the scaled inputs' range (``cfg.obs_scale``),
    about one in ten a fall; each next state is the one after unless the transition falls
    (then a reset). ``dtype`` casts the observations (None: float64)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    sc = np.asarray(cfg.obs_scale)
    cast = (lambda a: a) if dtype is None else (lambda a: a.astype(dtype))
    obs, out = rng.uniform(-1, 1, 4) * sc, []
    for _ in range(n):
        nxt = obs + rng.normal(0, 0.3, 4) * sc
        term = bool(rng.random() < 0.1)
        out.append((cast(obs), int(rng.integers(cfg.n_actions)),
                    0.0 if abs(nxt[0]) < 0.025 else -1.0, cast(nxt), term))
        obs = rng.uniform(-1, 1, 4) * sc if term else nxt
    return out


@pytest.fixture
def transitions():
    """``transitions(cfg, n, seed=0, dtype=None)``: synthetic learner transitions (the
    learner tests feed the same ones to two implementations)."""
    return _synthetic_transitions
