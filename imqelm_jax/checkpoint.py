"""Checkpoints of a batched protocol run with orbax-checkpoint.

A checkpoint holds the whole batched :class:`~imqelm_jax.protocol.RunState` (every run's
agent, environment, counters and PRNG key) and, as JSON, the chunk index to continue from,
the config and the run keys' seed. Since a run is a pure function of its key and config,
continuing from a checkpoint gives the same result as never stopping.
"""

from __future__ import annotations

import ast
import contextlib
import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import jax
import numpy as np

from imqelm_jax.outputs import WriteError, first_line, is_disk_full, write_json

FORMAT = "imqelm-sweep-checkpoint"
#: 2: RunState gained ``hyper`` (traced grid values); v1 checkpoints do not restore
VERSION = 2
#: the step a sweep saves an algorithm's finished state as
FINISHED = 10**9


class CheckpointError(RuntimeError):
    """A missing, unreadable or foreign checkpoint; the message names the folder."""


@contextlib.contextmanager
def _orbax_quiet():
    """orbax logs the tracebacks of a failed write or read (absl, level ERROR) before it
    raises; the caller reports the failure in one line naming the file instead."""
    log = logging.getLogger("absl")
    level = log.level
    log.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        log.setLevel(level)


def _closed_loop_noise(exc_type, exc, tb) -> bool:
    """tensorstore's callbacks for the reads or writes still in flight when an orbax
    restore or save fails call into the event loop that orbax has closed by then, and
    print that RuntimeError as a traceback, after the one-line error reporting the failure."""
    if exc_type is not RuntimeError or str(exc) != "Event loop is closed":
        return False
    while tb is not None:
        if tb.tb_frame.f_code.co_name == "call_soon_threadsafe":
            return True
        tb = tb.tb_next
    return False


def _hide_closed_loop_noise() -> None:
    """Installs (once) a ``sys.unraisablehook`` that drops :func:`_closed_loop_noise`;
    tensorstore reports those through it (``PyErr_WriteUnraisable``)."""
    import sys

    previous = sys.unraisablehook
    if getattr(previous, "_imqelm_hides_closed_loop", False):
        return

    def hook(unraisable):
        if not _closed_loop_noise(unraisable.exc_type, unraisable.exc_value,
                                  unraisable.exc_traceback):
            previous(unraisable)

    hook._imqelm_hides_closed_loop = True
    sys.unraisablehook = hook


def _manager(directory: Path, max_to_keep: int = 1):
    import orbax.checkpoint as ocp

    _hide_closed_loop_noise()
    return ocp.CheckpointManager(
        Path(directory).absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
    )


@_orbax_quiet()
def _stored(tree):
    """What is stored of a state: a NamedTuple or dict without its top-level fields that
    are None (an optional part a run does not have, such as ``RunState.test`` without the
    success test), so that adding such a field leaves the checkpoints of the runs that do
    not use it as they were, and older checkpoints restore."""
    if isinstance(tree, tuple) and hasattr(tree, "_asdict"):
        tree = tree._asdict()
    if isinstance(tree, dict):
        return {k: v for k, v in tree.items() if v is not None}
    return tree


def _rebuilt(template, restored):
    """``restored`` (what :func:`_stored` kept, as nested dicts) in the structure of
    ``template``: a field it lacks is None."""
    if restored is None:
        return None
    if isinstance(template, tuple) and hasattr(template, "_asdict"):
        return type(template)(**{k: _rebuilt(v, restored.get(k))
                                 for k, v in template._asdict().items()})
    if isinstance(template, dict):
        return {k: _rebuilt(v, restored.get(k)) for k, v in template.items()}
    return restored


def _disk_paths(step_dir: Path) -> set[tuple[str, ...]] | None:
    """The key paths of the stored state's leaves (orbax's ``_METADATA``), None if it
    cannot be read (orbax's own checks then speak)."""
    try:
        tree = json.loads((step_dir / "state" / "_METADATA").read_text())["tree_metadata"]
        return {tuple(ast.literal_eval(k)) for k in tree}
    except (OSError, ValueError, KeyError, TypeError, SyntaxError):
        return None


def _fitted(template, paths, prefix=()):
    """``template`` as nested dicts (NamedTuples too), without the optional parts (None)
    that the stored state does not have: a field added to a state after a checkpoint was
    written (None where it is not used, such as ``IMQELMState.kept``) restores from it as
    None."""
    if isinstance(template, tuple) and hasattr(template, "_asdict"):
        template = template._asdict()
    if not isinstance(template, dict):
        return template
    out = {}
    for k, v in template.items():
        if v is None and paths is not None and (*prefix, k) not in paths:
            continue
        out[k] = _fitted(v, paths, (*prefix, k))
    return out


def save(directory: Path, state, next_chunk: int, meta: dict[str, Any]) -> None:
    """Saves ``state`` as step ``next_chunk`` and waits until it is committed, so a kill
    right after returns loses nothing that was saved.

    A save that fails (a full disk) raises :class:`~imqelm_jax.outputs.WriteError` naming
    the step's folder; orbax commits a step by renaming its temporary folder, and deletes
    the older step only after that, so the previous checkpoint is still there to resume
    from."""
    import orbax.checkpoint as ocp

    body = {"format": FORMAT, "version": VERSION, "next_chunk": int(next_chunk), **meta}
    host_state = _stored(jax.device_get(state))
    target = Path(directory).absolute() / str(int(next_chunk))
    try:
        mngr = _manager(directory)
        try:
            mngr.save(int(next_chunk), args=ocp.args.Composite(
                state=ocp.args.StandardSave(host_state),
                meta=ocp.args.JsonSave(json.loads(json.dumps(body, default=_plain)))),
                force=True)
            mngr.wait_until_finished()
        finally:
            mngr.close()
        _write_digest(target)
    except Exception as e:
        if isinstance(e, WriteError):
            raise
        if isinstance(e, OSError) or is_disk_full(e):
            raise WriteError(target, e) from e
        raise


#: orbax writes this into a checkpoint's temporary folder just before the atomic rename
COMMIT_FILE = "commit_success.txt"


@_orbax_quiet()
def latest(directory: Path) -> int | None:
    """The newest finished step in ``directory`` (None: none).

    A save killed midway leaves ``<step>.orbax-checkpoint-tmp-*``, which orbax never lists.
    A folder named like a step but without the commit file is a step that orbax was deleting
    (``max_to_keep``) when the process died, or a foreign folder: it is skipped, so that a
    kill at any moment cannot make the resume pick a broken step over an older whole one.
    Where no step has the commit file at all (an orbax that does not write it), orbax's own
    latest step is used, so such checkpoints still resume."""
    directory = Path(directory)
    if not directory.is_dir():
        return None
    mngr = _manager(directory)
    try:
        steps = sorted(mngr.all_steps(), reverse=True)
    finally:
        mngr.close()
    committed = [s for s in steps if (directory / str(s) / COMMIT_FILE).is_file()]
    if committed:
        return committed[0]
    return steps[0] if steps else None


@_orbax_quiet()
def read_meta(directory: Path) -> dict | None:
    """The JSON part of the latest checkpoint (config, seed, run count, next chunk), without
    the state: cheap enough to check a --resume before anything is compiled. None: no
    checkpoint; CheckpointError: one that cannot be read."""
    import orbax.checkpoint as ocp

    step = latest(directory)
    if step is None:
        return None
    verify(directory, step)
    mngr = _manager(directory)
    try:
        return dict(mngr.restore(step, args=ocp.args.Composite(
            meta=ocp.args.JsonRestore()))["meta"])
    except Exception as e:  # orbax raises many types for truncated or foreign files
        raise CheckpointError(f"{directory}: cannot read checkpoint {step}: "
                              f"{first_line(e)}") from None
    finally:
        mngr.close()


@_orbax_quiet()
def restore(directory: Path, template) -> tuple[Any, int, dict]:
    """The latest checkpoint in ``directory`` restored into the structure of ``template``
    (a freshly initialised batched state of the same config and batch size)."""
    import orbax.checkpoint as ocp

    directory = Path(directory)
    step = latest(directory)
    if step is None:
        raise CheckpointError(f"{directory}: no finished checkpoint found")
    verify(directory, step)
    mngr = _manager(directory)
    try:
        meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise CheckpointError(f"{directory}: not a {FORMAT} v{VERSION} checkpoint (found "
                                  f"{meta.get('format')} v{meta.get('version')})")
        fitted = _fitted(_stored(template), _disk_paths(directory / str(step)))
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, fitted)
        out = mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract)))
    except CheckpointError:
        raise
    except Exception as e:  # orbax raises many types for truncated or foreign files
        raise CheckpointError(f"{directory}: cannot restore checkpoint {step}: "
                              f"{first_line(e)}") from None
    finally:
        mngr.close()
    return _rebuilt(template, out["state"]), int(meta["next_chunk"]), meta


#: written into a step's folder once orbax has committed it: each file's size and SHA-256.
#: orbax does not notice every truncated or overwritten file, and where it does, its error
#: is pages of tensorstore spec and tensorstore prints tracebacks from its callbacks after
#: it; checked first, a damaged file gets one line naming it. A step without it (older
#: checkpoints, or a kill between the commit and this file) is left to orbax's checks.
DIGEST_FILE = "imqelm_digest.json"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _write_digest(step_dir: Path) -> None:
    files = sorted(p for p in step_dir.rglob("*")
                   if p.is_file() and p.name != DIGEST_FILE and not p.name.endswith(".tmp"))
    write_json(step_dir / DIGEST_FILE, {"sha256": {
        p.relative_to(step_dir).as_posix(): [p.stat().st_size, _sha256(p)] for p in files}})


def verify(directory: Path, step: int) -> None:
    """Raises CheckpointError naming the first file of step ``step`` that is missing,
    truncated or changed since it was saved (see :data:`DIGEST_FILE`)."""
    step_dir = Path(directory) / str(step)
    path = step_dir / DIGEST_FILE
    if not path.is_file():
        return
    try:
        want = json.loads(path.read_text())["sha256"]
        items = [(rel, int(size), str(digest)) for rel, (size, digest) in want.items()]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise CheckpointError(f"{path}: unreadable (truncated or corrupt?)") from None
    for rel, size, digest in items:
        p = step_dir / rel
        if not p.is_file():
            raise CheckpointError(f"{p}: missing from checkpoint {step}")
        have = p.stat().st_size
        if have != size or _sha256(p) != digest:
            raise CheckpointError(f"{p}: truncated or corrupt ({have} bytes, saved as {size} "
                                  f"bytes with another SHA-256; checkpoint {step})")


def _plain(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)
