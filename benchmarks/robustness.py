"""Robustness of the trained controllers (the paper's "good robust performance" claim):
every controller whose training run succeeded, run frozen for the protocol's success length
(15000 steps) from the protocol's initial states, under perturbed robot parameters, sensor
noise and pushes, in one vmapped job per algorithm (``imqelm_jax.robustness``)::

    python -m benchmarks.robustness --from results/default      # controllers of a sweep
    python -m benchmarks.robustness --seeds 64 --algos im-elm-ac-grad,elm-ac-grad --out results/rob

With ``--from DIR`` the trained states are restored from ``DIR/checkpoints/<algo>`` (the
sweep's final batched state; ``DIR/results.json`` names the configs, seed and run count);
without it the algorithms are trained first with ``imqelm_jax.experiment.run_algo`` (``--seeds``,
``--algos``, ``--set``, ``--env-set``, ``--seed`` as in the sweep), their checkpoints and a
``results.json`` kept in ``--out`` so that ``--from OUT`` re-evaluates without training.

Beside the learners, the hand-designed reference LQR (``imqelm_jax.lqr``: discrete LQR on
``envs.twip.linear_model``, Q = diag(100, 1, 10, 1), R = 1, force clipped to +-max_force)
is run in the same conditions on the same trial keys (``--lqr-trials``, default 256; its
entry ``lqr`` has ``"reference": true``; ``--no-lqr`` skips it).

Writes ``OUT/robustness.json`` (every number, per condition and algorithm, and per
controller), ``OUT/robustness.txt`` (the table, then a chatter table) and
``OUT/figures/robustness.{png,svg}``. ``robustness.json`` holds ``conditions`` ({name:
{"kind": nominal | m | L | R | friction | noise | push, "level": relative change for the
parameters, sigma_theta in rad for the noise, N s for the pushes, ...}}, in table order),
``fractions`` ({name: {algorithm: fraction of trials that balance}}) and per algorithm
``rows`` (one per condition, in that order: counts, CIs, median chatter
``rms_theta_dot_median`` / ``rms_force_change_median`` over the balanced trials).
Conditions and their physical meaning: docs/robustness.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.cli import (
    UsageError,
    add_compile_cache_option,
    number,
    positive_int,
    start_compile_cache,
    start_host_devices,
)
from benchmarks.robustness_report import (  # noqa: F401 (chatter_table: the report's)
    chatter_table,
    condition_names,
    format_table,
    fractions,
    make_figure,
    targets,
)
from imqelm_jax import outputs
from imqelm_jax.experiment import PPO, run_algo, write_json

#: sweep folder layout: the final state of an algorithm is checkpoint step FINISHED
FINISHED = 10**9


def parse_args(argv):
    # the level defaults are imqelm_jax.robustness's PARAM_LEVELS, NOISE_LEVELS, ... written
    # out, so that a bad option is refused before JAX is imported (a test keeps them equal)
    ap = argparse.ArgumentParser(prog="python -m benchmarks.robustness", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--from", dest="source", metavar="DIR",
                    help="a benchmarks.sweep output folder to take the trained controllers "
                         "from (default: train them here)")
    ap.add_argument("--algos", default=None,
                    help="comma-separated algorithms (default: all in --from, else "
                         "im-q-elm,q-elm,im-elm-ac-grad,elm-ac-grad)")
    ap.add_argument("--seeds", default="64", help="training: runs per algorithm (>= 1)")
    ap.add_argument("--seed", default="0", help="training: base PRNG seed")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="training: override a config field (as in benchmarks.sweep)")
    ap.add_argument("--env-set", action="append", default=[], metavar="PARAM=VALUE",
                    help="training: override a robot parameter (as in benchmarks.sweep)")
    ap.add_argument("--trials", default="4",
                    help="trials per controller and condition, from the protocol's "
                         "initial-state distribution (1 to 10000)")
    ap.add_argument("--max-controllers", default="0",
                    help="evaluate at most this many successful runs per algorithm, the "
                         "first ones (0: all)")
    ap.add_argument("--steps", default=None,
                    help="steps a trial must last (default: the protocol's success_steps)")
    ap.add_argument("--param-levels", default="0.1,0.3",
                    help="relative changes of m, L, R, friction, each applied as -x and +x, "
                         "one factor at a time (each in (0, 0.9])")
    ap.add_argument("--noise-levels", default="0.001,0.002,0.005,0.01,0.02,0.05",
                    help="std of the noise on the observed theta, rad (each in (0, 1])")
    ap.add_argument("--noise-rate-ratio", default="10",
                    help="std on theta_dot (rad/s) = this x std on theta (rad), in [0, 1000]")
    ap.add_argument("--push-levels", default="0.005,0.01,0.02,0.05,0.1,0.2,0.3",
                    help="push sizes: horizontal impulse at the body's CoM, N s "
                         "(each in (0, 100])")
    ap.add_argument("--motor-levels", default=None,
                    help="relative changes of the motor constants K_t, K_b, each applied as "
                         "-x and +x (each in (0, 0.9]; 'none': no such condition; default "
                         "0.2 on a robot with a motor model, nxtway, none on twip)")
    ap.add_argument("--battery-volts", default=None,
                    help="battery voltages to test, V (each in (0, 20]; 'none': no such "
                         "condition; default 7.2,8.4 on a robot with a motor model, nxtway, "
                         "none on twip)")
    ap.add_argument("--push-interval", default="500",
                    help="one push at a random step of every window of this many steps "
                         "(1 to 1000000; 500 = one push per 5 s)")
    ap.add_argument("--eval-seed", default="1", help="PRNG seed of the test trials")
    ap.add_argument("--lqr-trials", default="256",
                    help="trials of the reference LQR (imqelm_jax.lqr) per condition, on the "
                         "same trial keys as the learners' first trials (1 to 10000)")
    ap.add_argument("--no-lqr", action="store_true", help="skip the reference LQR row")
    ap.add_argument("--batch", default="16", help="controllers per compiled call (1 to 4096)")
    ap.add_argument("--out", default=None,
                    help="output folder (default: DIR/robustness with --from, else "
                         "results/robustness)")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    add_compile_cache_option(ap)
    ap.add_argument("--no-figures", action="store_true", help="skip the figure")
    return ap.parse_args(argv)


_int = positive_int


def _float(name, text, lo, hi, lo_open=False):
    return number(name, text, lo, hi, lo_open=lo_open)


def _floats(name, text, lo, hi, lo_open=True):
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if not items:
        raise UsageError(f"{name} must list at least one number in "
                         f"{'(' if lo_open else '['}{lo:g}, {hi:g}]")
    return tuple(_float(f"{name}", t, lo, hi, lo_open) for t in items)


def _optional_floats(name, text, lo, hi):
    """None (the env's default), () for 'none', else the listed numbers."""
    if text is None:
        return None
    if str(text).strip().lower() == "none":
        return ()
    return _floats(name, text, lo, hi)


def check_args(args) -> dict:
    """The evaluation options, validated (UsageError names the option and its range)."""
    return {
        "trials": _int("--trials", args.trials, 1, 10_000),
        "max_controllers": _int("--max-controllers", args.max_controllers, 0, 1_000_000),
        "steps": None if args.steps is None else _int("--steps", args.steps, 1, 10_000_000),
        "param_levels": _floats("--param-levels", args.param_levels, 0.0, 0.9),
        "noise_levels": _floats("--noise-levels", args.noise_levels, 0.0, 1.0),
        "noise_rate_ratio": _float("--noise-rate-ratio", args.noise_rate_ratio, 0.0, 1000.0),
        "push_levels": _floats("--push-levels", args.push_levels, 0.0, 100.0),
        "motor_levels": _optional_floats("--motor-levels", args.motor_levels, 0.0, 0.9),
        "battery_volts": _optional_floats("--battery-volts", args.battery_volts, 0.0, 20.0),
        "push_interval": _int("--push-interval", args.push_interval, 1, 1_000_000),
        "eval_seed": _int("--eval-seed", args.eval_seed, 0, 2**31 - 1),
        "batch": _int("--batch", args.batch, 1, 4096),
        "lqr_trials": _int("--lqr-trials", args.lqr_trials, 1, 10_000),
    }


# ------------------------------------------------------------------ trained controllers


class Trained:
    """One algorithm's trained runs: config, batched agent states, training success."""

    def __init__(self, name, cfg, agents, success, n_runs, seed):
        self.name, self.cfg, self.agents = name, cfg, agents
        self.success = np.asarray(success, bool)
        self.n_runs, self.seed = n_runs, seed


def _restore(ckpt_dir: Path, cfg, n_runs: int, seed: int):
    """The final batched RunState of a sweep's algorithm, as a dict of its fields (or None
    if the sweep did not finish it)."""
    import jax
    import jax.numpy as jnp

    from imqelm_jax import checkpoint, protocol

    if checkpoint.latest(ckpt_dir) != FINISHED:
        return None
    base = jax.random.PRNGKey(seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n_runs))
    # shapes only: restoring needs the structure, not the values
    template = jax.eval_shape(jax.vmap(lambda k: protocol.init_run(k, cfg)), keys)._asdict()
    state, _, _ = checkpoint.restore(ckpt_dir, template)
    return state


def load_sweep(source: Path, algos, log) -> dict[str, Trained]:
    """The trained controllers of a benchmarks.sweep output folder."""
    from imqelm_jax import checkpoint
    from imqelm_jax import config as C

    path = source / "results.json"
    try:
        doc = json.loads(path.read_text())
        configs, n_runs, seed = doc["configs"], int(doc["n_runs"]), int(doc["seed"])
    except FileNotFoundError:
        raise UsageError(f"--from: {path} is missing (a benchmarks.sweep output folder has "
                         "results.json)") from None
    except (ValueError, KeyError, TypeError):
        raise UsageError(f"--from: {path} is not a benchmarks.sweep results file") from None
    names = list(configs) if algos is None else algos
    missing = [a for a in names if a not in configs]
    if missing:
        raise UsageError(f"--algos: {', '.join(missing)} not in {path} (it has "
                         f"{', '.join(configs)})")
    out = {}
    for name in names:
        cfg = C.from_dict(configs[name])
        log(f"{name}: restoring {n_runs} trained runs from {source / 'checkpoints' / name}")
        try:
            state = _restore(source / "checkpoints" / name, cfg, n_runs, seed)
        except checkpoint.CheckpointError as e:
            raise UsageError(f"--from: {e}") from None
        if state is None:
            raise UsageError(f"--from: {source / 'checkpoints' / name} holds no finished "
                             "run of the sweep (resume the sweep first)")
        out[name] = Trained(name, cfg, state["agent"], state["success"], n_runs, seed)
    return out


def train(args, out: Path, log, progress: bool) -> dict[str, Trained]:
    """Trains the algorithms with the sweep's own code; keeps a sweep-style folder in
    ``out`` (checkpoints and results.json), so ``--from out`` re-evaluates them."""
    from benchmarks import sweep
    from imqelm_jax import config as C

    argv = ["--seeds", args.seeds, "--seed", args.seed,
            "--algos", args.algos or "im-q-elm,q-elm,im-elm-ac-grad,elm-ac-grad"]
    for s in args.set:
        argv += ["--set", s]
    for s in args.env_set:
        argv += ["--env-set", s]
    sweep_args = sweep.parse_args(argv)
    n_runs, cfgs = sweep.build_configs(sweep_args)
    if sweep_args.run_ppo:
        raise UsageError(f"--algos: {PPO} is not a protocol algorithm; choose from "
                         f"{', '.join(C.algo_names())}")
    _check_env(cfgs)
    seed = int(args.seed)
    doc = {"env": next(iter(cfgs.values())).env, "n_runs": n_runs, "seed": seed,
           "source": "benchmarks.robustness",
           "configs": {a: C.to_dict(c) for a, c in cfgs.items()}, "algorithms": {}}
    out.mkdir(parents=True, exist_ok=True)
    trained = {}
    from imqelm_jax.checkpoint import CheckpointError

    programs: dict = {}  # an IM learner and its plain ablation share one compile
    for name, cfg in cfgs.items():
        log(f"{name}: training {n_runs} runs (checkpoints in {out / 'checkpoints' / name})")
        try:
            summary, _, state = run_algo(cfg, n_runs, seed, progress=progress,
                                         ckpt_dir=out / "checkpoints" / name,
                                         programs=programs)
        except CheckpointError as e:
            raise UsageError(f"--out: {e}; use another --out") from None
        doc["algorithms"][name] = summary
        write_json(out / "results.json", doc)
        trained[name] = Trained(name, cfg, state.agent, state.success, n_runs, seed)
    return trained


def protocol_params(cfg):
    """The nominal robot of ``cfg`` (its env with the config's overrides)."""
    from imqelm_jax import protocol

    return protocol.env_params(cfg)[1]


def _check_env(cfgs):
    for name, cfg in cfgs.items():
        from envs.base import ROBOTS

        if cfg.env not in ROBOTS:
            raise UsageError(f"--env: the robustness tests need a robot ({', '.join(ROBOTS)});"
                             f" {name} was trained on {cfg.env}")


# ------------------------------------------------------------------ evaluation


def evaluate_algo(t: Trained, cases, opts: dict, spec, progress: bool):
    """Every evaluated controller of ``t`` under every case; returns (run indices,
    Outcome of NumPy arrays shaped (controllers, cases, trials))."""
    import jax
    import jax.numpy as jnp

    from imqelm_jax import protocol
    from imqelm_jax import robustness as rb

    idx = np.flatnonzero(t.success)
    if opts["max_controllers"]:
        idx = idx[: opts["max_controllers"]]
    if idx.size == 0:
        empty = np.zeros((0, len(cases), opts["trials"]))
        return idx, rb.Outcome(empty.astype(np.int32), empty.astype(bool), empty.astype(bool))
    _, params = protocol.env_params(t.cfg)
    act = rb.policy(t.name, t.cfg.agent)
    # one compile for the algorithms whose greedy policies are one function (rb.shared)
    fn = rb.shared(("evaluate", spec), act, jax.tree.map(lambda x: jnp.asarray(x)[0], t.agents),
                   lambda pol: rb.make_evaluator(pol, spec))
    conds = rb.stack([c.condition for c in cases])
    keys = rb.trial_keys(opts["eval_seed"], opts["trials"])
    b = min(opts["batch"], idx.size)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(idx.size), desc=f"{t.name:>10s}", unit="ctrl", file=sys.stderr,
                   dynamic_ncols=True)
    parts = []
    for lo in range(0, idx.size, b):
        chunk = idx[lo: lo + b]
        # pad the last batch (with its first controller) so that one compile serves all
        padded = np.concatenate([chunk, np.full(b - chunk.size, chunk[0])])
        ctrl = jax.tree.map(lambda x, p=padded: jnp.asarray(x)[p], t.agents)
        res = jax.device_get(fn(ctrl, conds, keys, params))
        parts.append(jax.tree.map(lambda x, n=chunk.size: np.asarray(x)[:n], res))
        if bar is not None:
            bar.update(chunk.size)
    if bar is not None:
        bar.close()
    return idx, rb.Outcome(*(np.concatenate([getattr(p, f) for p in parts])
                             for f in rb.Outcome._fields))


#: the reference controller's name in robustness.json and the table
LQR = "lqr"
#: the same LQR with its force clipped to the learners' largest force level, where that is
#: below the robot's limit: the reference with the learners' force authority
LQR_CLIPPED = "lqr-clipped"


def outcome_rows(res) -> dict:
    """An Outcome's entries of robustness.json: the per-condition summary and, per
    evaluated controller and condition, the trials that balanced and that ended on NaN."""
    from imqelm_jax import robustness as rb

    return {"rows": rb.summarize(res),
            "per_controller_balanced": np.asarray(res.success).sum(-1).tolist(),
            "per_controller_nonfinite": np.asarray(res.nonfinite).sum(-1).tolist()}


def learner_force_range(cfg) -> float:
    """The largest |force level| of ``cfg``'s learner (1: the whole range, or a learner
    without levels)."""
    levels = getattr(cfg.agent, "force_levels", None)
    return float(max(abs(v) for v in levels)) if levels else 1.0


def evaluate_lqr(cfg, cases, opts: dict, spec, clip: float = 1.0):
    """The reference LQR (``imqelm_jax.lqr``: designed on the nominal robot of ``cfg``,
    force clipped to +-max_force, or to ``clip`` of it) under every case,
    ``opts["lqr_trials"]`` trials on the keys the learners' trials use. Returns (level
    gain, Outcome of NumPy arrays shaped (1, cases, trials))."""
    import jax
    import jax.numpy as jnp

    from imqelm_jax import lqr, protocol
    from imqelm_jax import robustness as rb

    _, params = protocol.env_params(cfg)
    gain = lqr.level_gain(params)
    act = lqr.act
    if clip < 1.0:
        def act(g, obs):
            return jnp.clip(lqr.act(g, obs), -clip, clip)
    fn = rb.make_evaluator(act, spec)
    conds = rb.stack([c.condition for c in cases])
    keys = rb.trial_keys(opts["eval_seed"], opts["lqr_trials"])
    res = jax.device_get(fn(jnp.asarray(gain)[None], conds, keys, params))
    return gain, rb.Outcome(*(np.asarray(getattr(res, f)) for f in rb.Outcome._fields))


@outputs.exits_on_write_error  # a full disk: one line naming the file, exit 1
def main(argv=None) -> int:
    from imqelm_jax import config as C

    args = parse_args(argv)
    try:
        opts = check_args(args)
        if args.source is not None and not Path(args.source).is_dir():
            raise UsageError(f"--from: {args.source} is not a folder")
        algos = (None if args.algos is None
                 else [a.strip() for a in args.algos.split(",") if a.strip()])
        if algos is not None:
            if not algos:
                raise UsageError("--algos must name at least one algorithm")
            for a in algos:
                if a not in C.algo_names():
                    raise UsageError(f"--algos: {a!r} is not one of "
                                     f"{', '.join(C.algo_names())}")
        if args.source is None:
            _int("--seeds", args.seeds, 1, 1_000_000)
            _int("--seed", args.seed, 0, 2**31 - 1)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.source is None:  # training shards over the host's cores, as the sweep does
        start_host_devices("all", int(args.seeds))
    try:
        start_compile_cache(args.compile_cache)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    import jax

    from imqelm_jax import robustness as rb

    quiet = args.quiet
    log = (lambda msg: None) if quiet else (lambda msg: print(msg, file=sys.stderr))
    t0 = time.perf_counter()
    source = None if args.source is None else Path(args.source).absolute()
    out = Path(args.out if args.out else (source / "robustness" if source else
                                          "results/robustness")).absolute()
    try:
        if source is not None:
            trained = load_sweep(source, algos, log)
            _check_env({n: t.cfg for n, t in trained.items()})
        else:
            trained = train(args, out, log, progress=not quiet)
    except (UsageError, C.ConfigError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    first = next(iter(trained.values()))
    steps = opts["steps"] or first.cfg.protocol.success_steps
    spec = rb.Spec(steps=steps, push_interval=opts["push_interval"])
    motor_model = bool(float(protocol_params(first.cfg).back_emf))
    defaults = {"motor_levels": rb.MOTOR_LEVELS if motor_model else (),
                "battery_volts": rb.BATTERY_VOLTS if motor_model else ()}
    extra = {k: defaults[k] if opts[k] is None else opts[k] for k in defaults}
    cases = rb.cases(opts["param_levels"], opts["noise_levels"], opts["noise_rate_ratio"],
                     opts["push_levels"], **extra)
    doc = {
        "env": first.cfg.env,
        "source": str(source) if source else f"trained here ({out})",
        "argv": list(sys.argv[1:] if argv is None else argv),
        "jax_version": jax.__version__,
        "spec": spec._asdict(),
        "trials": opts["trials"],
        "eval_seed": opts["eval_seed"],
        "noise_rate_ratio": opts["noise_rate_ratio"],
        "conditions": condition_names(cases),
        "algorithms": {},
    }
    for name, t in trained.items():
        n_ok = int(t.success.sum())
        log(f"{name}: {n_ok} of {t.n_runs} training runs succeeded"
            + (f"; evaluating {min(n_ok, opts['max_controllers'] or n_ok)} under "
               f"{len(cases)} conditions x {opts['trials']} trials" if n_ok else
               "; nothing to evaluate"))
        t1 = time.perf_counter()
        idx, res = evaluate_algo(t, cases, opts, spec, progress=not quiet)
        doc["algorithms"][name] = {
            "n_runs": t.n_runs,
            "training_seed": t.seed,
            "n_trained_successes": n_ok,
            "n_evaluated": int(idx.size),
            "run_indices": idx.tolist(),
            "eval_s": time.perf_counter() - t1,
            **outcome_rows(res),
        }
    if not args.no_lqr:
        log(f"{LQR}: the reference LQR under {len(cases)} conditions x {opts['lqr_trials']} "
            "trials")
        t1 = time.perf_counter()
        gain, res = evaluate_lqr(first.cfg, cases, opts, spec)
        from imqelm_jax import lqr

        doc["algorithms"][LQR] = {
            "reference": True,
            "design": {"q_diag": list(lqr.Q_DIAG), "r": lqr.R_WEIGHT,
                       "model": "envs.twip.linear_model, zero-order hold at dt, discrete LQR",
                       "gain_level": gain.tolist(),
                       "gain_force_N": (gain * float(
                           protocol_params(first.cfg).max_force)).tolist()},
            "n_runs": 1, "n_trained_successes": 1, "n_evaluated": 1, "run_indices": [0],
            "n_trials": opts["lqr_trials"],
            "eval_s": time.perf_counter() - t1,
            **outcome_rows(res),
        }
        clip = learner_force_range(first.cfg)
        if clip < 1.0:
            log(f"{LQR_CLIPPED}: the LQR with its force clipped to +-{clip:g} of the limit")
            t1 = time.perf_counter()
            _, res = evaluate_lqr(first.cfg, cases, opts, spec, clip=clip)
            doc["algorithms"][LQR_CLIPPED] = {
                **doc["algorithms"][LQR],
                "clip_level": clip,
                "eval_s": time.perf_counter() - t1,
                **outcome_rows(res),
            }
    doc["fractions"] = fractions(doc)
    if motor_model:  # the robot as built: a controller to deploy, judged by its targets
        doc["targets"] = targets(doc, LQR)
    doc["wall_s"] = time.perf_counter() - t0
    out.mkdir(parents=True, exist_ok=True)
    table = format_table(doc)
    print(table)
    for name, r in doc["algorithms"].items():
        bad = sum(row["n_nonfinite"] for row in r["rows"])
        if bad:
            print(f"warning: {name}: {bad} trials ended on a NaN/inf state (counted as "
                  "failures)", file=sys.stderr)
    outputs.write_text(out / "robustness.txt", table + "\n")
    if not args.no_figures and any(r["n_evaluated"] for r in doc["algorithms"].values()):
        doc["figures"] = make_figure(doc, out)
        print(f"wrote {len(doc['figures'])} figure files to {out / 'figures'}")
    write_json(out / "robustness.json", doc)
    print(f"wrote {out / 'robustness.json'} ({doc['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
