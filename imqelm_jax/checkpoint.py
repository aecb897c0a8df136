"""Checkpoints of a batched protocol run with orbax-checkpoint.

A checkpoint holds the whole batched :class:`~imqelm_jax.protocol.RunState` (every run's
agent, environment, counters and PRNG key) and, as JSON, the chunk index to continue from,
the config and the run keys' seed. Since a run is a pure function of its key and config,
continuing from a checkpoint gives the same result as never stopping.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

FORMAT = "imqelm-sweep-checkpoint"
#: 2: RunState gained ``hyper`` (traced grid values); v1 checkpoints do not restore
VERSION = 2


class CheckpointError(RuntimeError):
    """A missing, unreadable or foreign checkpoint; the message names the folder."""


def _manager(directory: Path, max_to_keep: int = 1):
    import orbax.checkpoint as ocp

    return ocp.CheckpointManager(
        Path(directory).absolute(),
        options=ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True),
    )


def save(directory: Path, state, next_chunk: int, meta: dict[str, Any]) -> None:
    """Saves ``state`` as step ``next_chunk`` and waits until it is committed, so a kill
    right after returns loses nothing that was saved."""
    import orbax.checkpoint as ocp

    mngr = _manager(directory)
    body = {"format": FORMAT, "version": VERSION, "next_chunk": int(next_chunk), **meta}
    mngr.save(int(next_chunk), args=ocp.args.Composite(
        state=ocp.args.StandardSave(jax.device_get(state)),
        meta=ocp.args.JsonSave(json.loads(json.dumps(body, default=_plain)))), force=True)
    mngr.wait_until_finished()
    mngr.close()


#: orbax writes this into a checkpoint's temporary folder just before the atomic rename
COMMIT_FILE = "commit_success.txt"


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


def read_meta(directory: Path) -> dict | None:
    """The JSON part of the latest checkpoint (config, seed, run count, next chunk), without
    the state: cheap enough to check a --resume before anything is compiled. None: no
    checkpoint; CheckpointError: one that cannot be read."""
    import orbax.checkpoint as ocp

    step = latest(directory)
    if step is None:
        return None
    mngr = _manager(directory)
    try:
        return dict(mngr.restore(step, args=ocp.args.Composite(
            meta=ocp.args.JsonRestore()))["meta"])
    except Exception as e:  # orbax raises many types for truncated or foreign files
        raise CheckpointError(f"{directory}: cannot read checkpoint {step}: {e}") from None
    finally:
        mngr.close()


def restore(directory: Path, template) -> tuple[Any, int, dict]:
    """The latest checkpoint in ``directory`` restored into the structure of ``template``
    (a freshly initialised batched state of the same config and batch size)."""
    import orbax.checkpoint as ocp

    directory = Path(directory)
    step = latest(directory)
    if step is None:
        raise CheckpointError(f"{directory}: no finished checkpoint found")
    mngr = _manager(directory)
    try:
        meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        if meta.get("format") != FORMAT or meta.get("version") != VERSION:
            raise CheckpointError(f"{directory}: not a {FORMAT} v{VERSION} checkpoint (found "
                                  f"{meta.get('format')} v{meta.get('version')})")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, template)
        out = mngr.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract)))
    except CheckpointError:
        raise
    except Exception as e:  # orbax raises many types for truncated or foreign files
        raise CheckpointError(f"{directory}: cannot restore checkpoint {step}: {e}") from None
    finally:
        mngr.close()
    return out["state"], int(meta["next_chunk"]), meta


def _plain(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)
