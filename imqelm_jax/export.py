"""Export one run's trained controller from a sweep's results (``benchmarks.sweep``) to a
framework-free, versioned format (``docs/export.md``)::

    python -m imqelm_jax.export --from results --out export/
    python -m imqelm_jax.export --from results --algo im-elm-ac-grad --out export/
    python -m imqelm_jax.export --from results --algo q-elm --run 3 --out export/ --force

Two kinds of controller: ``q_elm``, the closed-form learner's ELMs (``im-q-elm``,
``q-elm``, ``random-search``), and ``actor_critic``, the actor-critic reading's nets
(``im-elm-ac-grad``, ``elm-ac-grad``, ``adhdp``; ``baselines.adhdp.act_greedy``). The kind
follows from the networks in ``runs_<algo>.npz``.
Writes into ``--out`` (a new folder; an existing one only with ``--force``):

* ``controller.json``: format name, version and kind, the observation order and units,
  every number the policy needs (obs_scale, the action ELM's actor_obs_scale,
  force_levels, max_force in N, activation, the network arrays as lists, ...), the
  robot's parameters (incl. dt) and provenance (algorithm, run index, seed, success);
* ``controller.npz``: the same network arrays, exactly;
* ``controller.h``: a C header with the weights as ``static const float`` arrays and
  ``float imqelm_force(const float obs[4])`` returning newtons;
* for a controller trained on ``nxtway``, also the NXT unit ``controller_nxt.h`` and
  ``controller_nxt.c`` (:mod:`imqelm_jax.export_nxt`): raw gyro, encoder and battery
  readings in, the motors' PWM duty out.

``--algo`` defaults to the first algorithm of ``results.json`` (in sweep order) whose runs
file holds exportable networks and a successful run; the run defaults to the first
successful one. A run that never balanced is refused unless ``--allow-unsuccessful``.
Every error is one line naming the file and the problem, exit 2.
``imqelm_jax.numpy_controller`` loads the result without JAX.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from imqelm_jax import export_nxt, outputs
from imqelm_jax.export_c import c_header, c_header_actor_critic  # noqa: F401 (this API's)
from imqelm_jax.numpy_controller import (
    FORMAT,
    FORMAT_VERSION,
    OBS_NAMES,
    OBS_UNITS,
    doc_actor_obs_scale,
)

#: the per-run arrays every export needs from ``runs_<algo>.npz``
RUN_FIELDS = ("success", "failures", "steps")
#: and those of each kind (``benchmarks.sweep.save_runs`` writes them)
ELM_ARRAYS = ("q_w", "q_b", "q_beta", "actor_w", "actor_b", "actor_beta")
AC_ARRAYS = ("ac_actor_w1", "ac_actor_w2", "ac_critic_w1", "ac_critic_w2")
NEEDED = RUN_FIELDS + ELM_ARRAYS  # kind q_elm
AC_NEEDED = RUN_FIELDS + AC_ARRAYS  # kind actor_critic
#: the agent config fields the policy needs, per kind
AGENT_FIELDS = ("obs_scale", "force_levels", "action_input_gain", "q_head", "activation",
                "behaviour", "n_hidden")
AC_AGENT_FIELDS = ("obs_scale", "n_hidden")
#: the actor-critic nets' g (``baselines.adhdp.bipolar``, fixed there, not a config field)
AC_ACTIVATION = "bipolar_sigmoid"


class ExportError(Exception):
    """A problem with the inputs or the output folder; the message names the file."""


# ------------------------------------------------------------------ reading a sweep


def load_results(results_dir) -> dict:
    """``results.json`` of a sweep, checked to be one."""
    path = Path(results_dir) / "results.json"
    if not Path(results_dir).is_dir():
        raise ExportError(f"{results_dir}: no such results folder")
    if not path.is_file():
        raise ExportError(f"{path}: missing (run `python -m benchmarks.sweep --out "
                          f"{results_dir}` first)")
    try:
        doc = json.loads(path.read_text())
    except UnicodeDecodeError:
        raise ExportError(f"{path}: not a text file") from None
    except json.JSONDecodeError as e:
        raise ExportError(f"{path}: not valid JSON (truncated or corrupt? {e.msg} at line "
                          f"{e.lineno})") from None
    missing = [k for k in ("configs", "env_params", "algorithms") if
               not isinstance(doc, dict) or not isinstance(doc.get(k), dict)]
    if missing:
        raise ExportError(f"{path}: not a benchmarks.sweep results file (no "
                          f"{', '.join(repr(m) for m in missing)})")
    return doc


def load_runs(results_dir, algo: str) -> dict[str, np.ndarray]:
    """The per-run arrays of ``runs_<algo>.npz``, checked for the fields and shapes an
    export needs."""
    path = Path(results_dir) / f"runs_{algo}.npz"
    if not path.is_file():
        have = sorted(p.name for p in Path(results_dir).glob("runs_*.npz"))
        raise ExportError(f"{path}: missing (present: {', '.join(have) or 'none'})")
    try:
        with np.load(path, allow_pickle=False) as d:
            runs = {k: np.asarray(d[k]) for k in d.files}
    except Exception as e:  # a damaged zip raises BadZipFile, EOFError, zlib.error, ...
        raise ExportError(f"{path}: not a readable .npz (truncated or corrupt? "
                          f"{type(e).__name__}: {e})") from None
    kind = runs_kind(runs)
    needed = AC_NEEDED if kind == "actor_critic" else NEEDED
    missing = [k for k in needed if k not in runs]
    if missing:
        if kind == "actor_critic" or "q_w" in runs:
            what = "not a complete runs file"
        else:  # neither kind's networks: say what would have been needed for either
            missing = [k for k in RUN_FIELDS if k not in runs] + [
                f"{' '.join(ELM_ARRAYS)} (IM-Q-ELM) or {' '.join(AC_ARRAYS)} (actor-critic)"]
            what = ("no networks to export (only im-q-elm, q-elm, random-search, "
                    "im-elm-ac-grad, elm-ac-grad and adhdp runs have them; files from an "
                    "older benchmarks.sweep lack the actor-critic ones)")
        raise ExportError(f"{path}: {what}: missing arrays {', '.join(missing)}")
    n = runs["success"].shape[0] if runs["success"].ndim == 1 else -1
    if n < 1 or any(runs[k].shape[:1] != (n,) for k in needed):
        raise ExportError(f"{path}: arrays disagree on the number of runs "
                          + ", ".join(f"{k}{runs[k].shape}" for k in needed))
    if kind == "actor_critic":
        nh = runs["ac_actor_w2"].shape[-1]
        shapes = {"ac_actor_w1": (n, 4, nh), "ac_actor_w2": (n, nh),
                  "ac_critic_w1": (n, 5, nh), "ac_critic_w2": (n, nh)}
        for k, s in shapes.items():
            if runs[k].shape != s:
                raise ExportError(f"{path}: {k} has shape {runs[k].shape}, expected {s}")
        return runs
    nh = runs["q_b"].shape[-1]
    shapes = {"q_w": (n, 5, nh), "q_b": (n, nh), "q_beta": (n, nh + 1, 2),
              "actor_w": (n, 4, runs["actor_b"].shape[-1]),
              "actor_beta": (n, runs["actor_b"].shape[-1] + 1, 1)}
    for k, s in shapes.items():
        if runs[k].shape != s:
            raise ExportError(f"{path}: {k} has shape {runs[k].shape}, expected {s}")
    return runs


def runs_kind(runs) -> str:
    """The controller kind a runs file's networks give: ``actor_critic`` where it has the
    ``ac_*`` nets, else ``q_elm``."""
    return "actor_critic" if any(k in runs for k in AC_ARRAYS) else "q_elm"


def default_algo(results_dir, results: dict) -> tuple[str, list[str]]:
    """The algorithm to export when ``--algo`` is not given: the first of ``results.json``
    (sweep order) whose ``runs_<algo>.npz`` has exportable networks and a successful run;
    else the first with exportable networks (its export then says that no run succeeded);
    else the first with a runs file (its export then says what is wrong with it). Also
    returns the algorithms passed over for an unreadable runs file or one without networks
    (named in the error when the chosen one cannot be exported either)."""
    where = Path(results_dir) / "results.json"
    names = list(results["algorithms"]) or list(results["configs"])
    present = [a for a in names if (Path(results_dir) / f"runs_{a}.npz").is_file()]
    if not present:
        raise ExportError(f"{where}: no runs_<algo>.npz beside it for any of its algorithms "
                          f"({', '.join(names) or 'none'})")
    exportable, skipped = [], []
    for a in present:
        try:
            with np.load(Path(results_dir) / f"runs_{a}.npz", allow_pickle=False) as d:
                files = set(d.files)
                if not {"success", "q_w"} <= files and not {"success", *AC_ARRAYS} <= files:
                    skipped.append(a)
                    continue
                success = np.asarray(d["success"]).astype(bool)
        except Exception:  # a damaged file: skipped here, reported if nothing else fits
            skipped.append(a)
            continue
        if success.any():
            return a, skipped
        exportable.append(a)
    return (exportable or present)[0], skipped


def choose_run(runs: dict, run: int | None, allow_unsuccessful: bool, where: str) -> int:
    """The run to export: ``run``, or the first successful one."""
    success = runs["success"].astype(bool)
    n = len(success)
    if run is None:
        ok = np.flatnonzero(success)
        if len(ok):
            return int(ok[0])
        if not allow_unsuccessful:
            raise ExportError(f"{where}: no run of the {n} balanced (none succeeded); pass "
                              "--run I --allow-unsuccessful to export one anyway")
        return int(np.argmax(runs["steps"]))
    if not 0 <= run < n:
        raise ExportError(f"{where}: --run {run} out of range (the file has runs 0 to "
                          f"{n - 1})")
    if not success[run] and not allow_unsuccessful:
        good = np.flatnonzero(success)
        hint = (f"; successful runs: {', '.join(map(str, good[:10]))}" if len(good)
                else "; no run succeeded")
        raise ExportError(f"{where}: run {run} never balanced ({int(runs['failures'][run])} "
                          f"falls, unsuccessful){hint}; pass --allow-unsuccessful to export "
                          "it anyway")
    return int(run)


# ------------------------------------------------------------------ the controller document


def _config_env_arrays(results, runs, algo, run, source, agent_fields, names, what):
    """The run's config, robot parameters and network arrays, checked."""
    where = f"{source}/results.json" if source else "results.json"
    cfg = results["configs"].get(algo)
    if not isinstance(cfg, dict) or not isinstance(cfg.get("agent"), dict):
        raise ExportError(f"{where}: no config for algorithm {algo!r} (configs: "
                          f"{', '.join(results['configs']) or 'none'})")
    agent = cfg["agent"]
    try:  # a file written before a learner was renamed: refused with the new name
        from imqelm_jax import config as C

        C.from_dict({**cfg, "algo": cfg.get("algo", algo)})
    except C.ConfigError as e:
        raise ExportError(f"{where}: configs.{algo}: {e}") from None
    except (KeyError, TypeError):
        pass  # incomplete configs are reported field by field below
    missing = [k for k in agent_fields if k not in agent]
    if missing:
        raise ExportError(f"{where}: configs.{algo}.agent lacks {', '.join(missing)} "
                          f"(not an {what} config)")
    env = dict(results["env_params"])
    for k in ("dt", "max_force", "R", "m", "L", "g"):
        if not isinstance(env.get(k), (int, float)):
            raise ExportError(f"{where}: env_params.{k} missing or not a number")
    arrays = {k: np.asarray(runs[k][run], np.float32) for k in names}
    bad = [k for k, v in arrays.items() if not np.all(np.isfinite(v))]
    if bad:
        raise ExportError(f"{source}/runs_{algo}.npz: run {run} has non-finite weights in "
                          f"{', '.join(bad)}")
    return cfg, agent, env, arrays


def _hidden_check(n: int, agent: dict, algo: str, source: str) -> None:
    if n != agent["n_hidden"]:
        raise ExportError(f"{source}/runs_{algo}.npz: {n} hidden units but "
                          f"configs.{algo}.agent.n_hidden is {agent['n_hidden']} "
                          "(files from different sweeps?)")


def _provenance(results: dict, runs: dict, cfg: dict, algo: str, run: int,
                source: str) -> dict:
    """The ``provenance`` object: where the run came from and how it did."""
    seed = results.get("seed")
    success = bool(runs["success"][run])
    return {
        "algorithm": algo,
        "run_index": run,
        "seed": seed,
        "run_key": (f"jax.random.fold_in(jax.random.PRNGKey({seed}), {run})"
                    if seed is not None else None),
        "succeeded": success,
        "failures": int(runs["failures"][run]),
        "failures_before_success": int(runs["failures"][run]) if success else None,
        "steps": int(runs["steps"][run]),
        "balance_time_s": (float(runs["balance_time_s"][run]) if "balance_time_s" in runs
                           and success and math.isfinite(float(runs["balance_time_s"][run]))
                           else None),
        "attempt_steps": cfg.get("protocol", {}).get("success_steps"),
        "env": results.get("env", "twip"),
        "source": str(source),
        "jax_version": results.get("jax_version"),
        "exported_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "config": cfg,
    }


def _actor_obs_scale(agent: dict, algo: str, source: str) -> list[float]:
    """The action ELM's input divisors: the config's ``actor_obs_scale``, or its
    ``obs_scale`` where that is empty or absent (``imqelm._actor_scale``)."""
    where = f"{source}/results.json" if source else "results.json"
    # absent from the configs of results written before it
    v = agent.get("actor_obs_scale")
    if v is None or (isinstance(v, (list, tuple)) and len(v) == 0):
        v = agent["obs_scale"]
    ok = (isinstance(v, (list, tuple)) and len(v) == 4
          and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                  and math.isfinite(x) and x > 0 for x in v))
    if not ok:
        raise ExportError(f"{where}: configs.{algo}.agent.actor_obs_scale is {v!r}, "
                          "expected 4 positive numbers (or empty: obs_scale)")
    return [float(x) for x in v]


def build(results: dict, runs: dict, algo: str, run: int, source: str = "") -> dict:
    """The ``controller.json`` document of run ``run`` of ``algo``; its kind follows from
    the networks in ``runs``."""
    if runs_kind(runs) == "actor_critic":
        return build_actor_critic(results, runs, algo, run, source)
    cfg, agent, env, arrays = _config_env_arrays(results, runs, algo, run, source,
                                                 AGENT_FIELDS, ELM_ARRAYS, "IM-Q-ELM")
    _hidden_check(arrays["q_b"].shape[0], agent, algo, source)
    if agent["behaviour"] != "actor":  # the only behaviour since the Q reading's retirement
        where = f"{source}/results.json" if source else "results.json"
        raise ExportError(f"{where}: configs.{algo}.agent.behaviour is "
                          f"{agent['behaviour']!r}, expected 'actor'")
    prov = _provenance(results, runs, cfg, algo, run, source)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": "q_elm",
        "policy": "actor_nearest",
        "obs": [{"name": n, "unit": u} for n, u in zip(OBS_NAMES, OBS_UNITS, strict=True)],
        "obs_scale": [float(v) for v in agent["obs_scale"]],
        # the action ELM's own divisors, always written (resolved: obs_scale when the
        # config leaves it empty); a reader of an older file without it uses obs_scale
        "actor_obs_scale": _actor_obs_scale(agent, algo, source),
        "force_levels": [float(v) for v in agent["force_levels"]],
        "max_force_N": float(env["max_force"]),
        "action_input_gain": float(agent["action_input_gain"]),
        "q_head": agent["q_head"],
        "activation": agent["activation"],
        "n_hidden": int(agent["n_hidden"]),
        "q": {f: arrays[f"q_{f}"].tolist() for f in ("w", "b", "beta")},
        "actor": {f: arrays[f"actor_{f}"].tolist() for f in ("w", "b", "beta")},
        "env": env,
        "provenance": prov,
    }


def build_actor_critic(results: dict, runs: dict, algo: str, run: int,
                       source: str = "") -> dict:
    """The ``controller.json`` document (kind ``actor_critic``) of run ``run`` of ``algo``:
    the nets of ``baselines.adhdp.ADHDPState``, whose greedy policy is
    ``adhdp.act_greedy``: level +1 where the action net's u >= 0 else -1, times max_force
    (``protocol._step``: ``force = level * params.max_force``)."""
    cfg, agent, env, arrays = _config_env_arrays(results, runs, algo, run, source,
                                                 AC_AGENT_FIELDS, AC_ARRAYS, "actor-critic")
    _hidden_check(arrays["ac_actor_w2"].shape[0], agent, algo, source)
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "kind": "actor_critic",
        "policy": "actor_sign",
        "obs": [{"name": n, "unit": u} for n, u in zip(OBS_NAMES, OBS_UNITS, strict=True)],
        "obs_scale": [float(v) for v in agent["obs_scale"]],
        # index 0 where u < 0, index 1 where u >= 0 (adhdp.act's action index)
        "force_levels": [-1.0, 1.0],
        "max_force_N": float(env["max_force"]),
        "activation": AC_ACTIVATION,
        "n_hidden": int(agent["n_hidden"]),
        "actor": {f: arrays[f"ac_actor_{f}"].tolist() for f in ("w1", "w2")},
        "critic": {f: arrays[f"ac_critic_{f}"].tolist() for f in ("w1", "w2")},
        "env": env,
        "provenance": _provenance(results, runs, cfg, algo, run, source),
    }


# ------------------------------------------------------------------ writing


def writes_nxt_unit(doc: dict) -> bool:
    """Whether the export of ``doc`` includes the NXT unit (``controller_nxt.h``, ``.c``):
    a controller trained on the robot as built, env ``nxtway`` (the run's config says)."""
    cfg = doc.get("provenance", {}).get("config") or {}
    return cfg.get("env", doc.get("provenance", {}).get("env")) == "nxtway"


def write(out_dir, doc: dict, force: bool = False) -> list[Path]:
    """Writes controller.json, controller.npz and controller.h into ``out_dir``, and for a
    controller of env ``nxtway`` the NXT unit controller_nxt.h, controller_nxt.c; an
    existing ``out_dir`` only with ``force``. Each file is written atomically."""
    out = Path(out_dir)
    if out.exists() and not force:
        raise ExportError(f"{out}: already exists; pass --force to overwrite, or choose "
                          "another --out")
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    if doc.get("kind") == "actor_critic":
        arrays = {f"{net}_{f}": np.asarray(doc[net][f], np.float32)
                  for net in ("actor", "critic") for f in ("w1", "w2")}
    else:
        arrays = {f"{net}_{f}": np.asarray(doc[net][f], np.float32)
                  for net in ("q", "actor") for f in ("w", "b", "beta")}
        arrays["actor_obs_scale"] = np.asarray(doc_actor_obs_scale(doc), np.float32)
    arrays["obs_scale"] = np.asarray(doc["obs_scale"], np.float32)
    arrays["force_levels"] = np.asarray(doc["force_levels"], np.float32)
    arrays["max_force_N"] = np.asarray(doc["max_force_N"], np.float32)
    arrays["format_version"] = np.asarray(doc["format_version"], np.int32)
    files = {
        "controller.json": json.dumps(doc, indent=1),
        "controller.h": c_header(doc),
    }
    if writes_nxt_unit(doc):
        files.update(export_nxt.c_unit(doc))
    written = []
    for name, text in files.items():
        outputs.write_text(out / name, text)
        written.append(out / name)
    outputs.savez(out / "controller.npz", **arrays)
    written.append(out / "controller.npz")
    return written


def export(results_dir, algo: str | None, out_dir, run: int | None = None,
           force: bool = False, allow_unsuccessful: bool = False) -> dict:
    """Reads the sweep in ``results_dir`` and exports run ``run`` (default: the first
    successful run) of ``algo`` (default: :func:`default_algo`). Returns the controller
    document."""
    results = load_results(results_dir)
    skipped = []
    if algo is None:
        algo, skipped = default_algo(results_dir, results)
    try:
        runs = load_runs(results_dir, algo)
        where = str(Path(results_dir) / f"runs_{algo}.npz")
        r = choose_run(runs, run, allow_unsuccessful, where)
        doc = build(results, runs, algo, r, str(results_dir))
    except ExportError as e:
        others = [a for a in skipped if a != algo]
        if not others:
            raise
        # e.g. runs files of the actor-critic reading from before save_runs kept its nets
        raise ExportError(f"{e} (default --algo {algo}; passed over "
                          f"{', '.join(others)}: runs files unreadable or without "
                          "networks, from an older benchmarks.sweep?)") from None
    if Path(out_dir).exists() and not force:  # checked before anything is written
        raise ExportError(f"{out_dir}: already exists; pass --force to overwrite, or choose "
                          "another --out")
    write(out_dir, doc, force=force)
    return doc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m imqelm_jax.export", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--from", dest="src", required=True, metavar="RESULTS_DIR",
                    help="a benchmarks.sweep output folder (results.json, runs_*.npz)")
    ap.add_argument("--algo", default=None,
                    help="algorithm (default: the first in results.json with exportable "
                         "networks and a successful run)")
    ap.add_argument("--run", type=int, default=None, metavar="I",
                    help="run index (default: the first successful run)")
    ap.add_argument("--out", required=True, metavar="DIR", help="new output folder")
    ap.add_argument("--force", action="store_true", help="write into an existing --out")
    ap.add_argument("--allow-unsuccessful", action="store_true",
                    help="export a run that never balanced")
    args = ap.parse_args(argv)
    try:
        doc = export(args.src, args.algo, args.out, args.run, args.force,
                     args.allow_unsuccessful)
    except ExportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except outputs.WriteError as e:  # a full disk: the files written before are whole
        print(f"error: {e}", file=sys.stderr)
        return 1
    p = doc["provenance"]
    names = ["controller.json", "controller.npz", "controller.h"]
    if writes_nxt_unit(doc):
        names += list(export_nxt.FILES)
    print(f"exported {p['algorithm']} run {p['run_index']} ({doc['kind']}, "
          f"{'succeeded' if p['succeeded'] else 'unsuccessful'}) to {args.out}: "
          + ", ".join(names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
