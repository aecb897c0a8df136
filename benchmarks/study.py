"""The study of the readings and design choices the paper leaves open (issue 3).

    python -m benchmarks.study                       # every variant, 256 seeds, robot
    python -m benchmarks.study --seeds 64 --variants paper,gamma-0.95
    python -m benchmarks.study --list

Each variant is a preset with a few config overrides; every variant runs on the same seeds
with IM on and off (each preset's pair, ``PAIRS``). Writes ``<out>/study.json`` (after each
variant) and a Markdown table ``<doc>`` (default ``docs/learning.md``) generated from the
runs: success rate, median failures with 95 % CI, balance time, mean trial length, and the
IM-minus-plain difference.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from imqelm_jax import outputs

# name -> (what it is, config overrides, env overrides). Each variant overrides one preset
# (VARIANT_PRESET; the "paper" preset where not listed) and runs as that preset's
# (IM on, IM off) pair (PAIRS) on the same seeds
PAIRS = {"paper": ("im-q-elm", "q-elm"), "grad-ac": ("im-elm-ac-grad", "elm-ac-grad"),
         "q-reading": ("im-q-discrete", "q-discrete")}
#: the IM weights of the gradient reading's first preset (xi 0.5, lam 1), at which the
#: elm-ac-* rows were run
_XI05 = {"agent.xi": 0.5, "agent.lam": 1.0}
#: learning rates 0: the gradient reading's nets keep their random draw (no learning)
_FROZEN = {"agent.lr_initial": 0.0, "agent.lr_final": 0.0, "agent.lr_decrement": 0.0}
#: the closed-form learner without learning: its output weights keep their random draw
_NO_LEARN = {"agent.learn": False}
#: the paper preset's defaults before session 6 (bang-bang, one input scale, 3 trials within
#: 100 steps, xi 2)
_PREVIOUS = {"agent.force_levels": "-1,1", "agent.actor_obs_scale": "",
             "agent.stuck_history": 3, "agent.stuck_diff": 100, "agent.xi": 2.0}
_EVERY_FALL = {"agent.reinit_when_stuck": True, "agent.stuck_diff": 1_000_000,
               "agent.stuck_max_len": 1_000_000_000}
VARIANTS: dict[str, tuple[str, dict, dict]] = {
    "paper": ("the paper preset: IM-Q-ELM solved in closed form (action ELM Net(4,8,1) at "
              "its own input scale, evaluation ELM Net(5,8,2) Q = V + (a - abar) F, fixed "
              "random hidden layers, recursive least squares with forgetting, 21 force "
              "levels, re-drawn when the last 2 trials lie within 200 steps; "
              "imqelm_jax/imqelm.py defaults)", {}, {}),
    "paper-previous": ("the paper preset as it was before (session 6): bang-bang force, the "
                       "action ELM at the evaluation ELM's input scale, re-drawn when the last "
                       "3 trials lie within 100 steps, xi 2", _PREVIOUS, {}),
    "paper-bang-bang": ("bang-bang force at the limit (levels -1, +1) instead of 21 levels",
                        {"agent.force_levels": "-1,1"}, {}),
    "paper-narrow-actor": ("the action ELM at the evaluation ELM's input scale (0.025 rad, "
                           "0.25 rad/s, 0.25 m, 0.25 m/s) instead of its own wider one",
                           {"agent.actor_obs_scale": ""}, {}),
    "paper-stuck-3": ("re-drawn when the last 3 trials lie within 100 steps (not 2 within "
                      "200)", {"agent.stuck_history": 3, "agent.stuck_diff": 100}, {}),
    "paper-xi-2": ("IM weight xi 2 (gamma + xi lam / 2 = 1.11: the evaluation has no finite "
                   "fixed point where H is linear)", {"agent.xi": 2.0}, {}),
    "paper-window": ("both ELMs solved in batch form every 64 steps over a replay window of "
                     "2048 transitions (least-squares policy iteration), not recursively "
                     "each step", {"agent.solver": "window"}, {}),
    "paper-no-restart": ("the paper preset without re-drawing (one random hidden layer per "
                         "run)", {"agent.reinit_when_stuck": False}, {}),
    "paper-no-mirror": ("without the mirrored transition (-s, -a, r, -s')",
                        {"agent.mirror": False}, {}),
    "paper-rls": ("the evaluation ELM by regression on eq. 7's targets (RLS) instead of "
                  "LSTD", {"agent.critic": "rls"}, {}),
    "paper-wide-scale": ("the evaluation ELM's inputs scaled by Si & Wang's 12 deg, 120 deg/s, "
                         "2.4 m, 1.5 m/s (its hidden units nearly linear where the robot "
                         "balances)", {"agent.obs_scale": "0.2094,2.094,2.4,1.5"}, {}),
    "paper-no-noise-decay": ("exploration noise 0.5 throughout (no decay per fall)",
                             {"agent.noise_decay": 1.0}, {}),
    "paper-fall-eq2": ("a fall valued as eq. 2's -1/(1 - gamma) (fall_scale 1)",
                       {"agent.fall_scale": 1.0}, {}),
    "paper-greedy-actor": ("the action ELM fitted to argmax_a Q over the levels, not to "
                           "the gradient step", {"agent.actor_target": "greedy"}, {}),
    "paper-bootstrap-max": ("eq. 5's max_a Q(s', a) as the bootstrap (not V under the "
                            "policy)", {"agent.bootstrap": "max"}, {}),
    "control-no-learning": ("control: the paper preset without learning (output weights "
                            "keep their random draw; the re-draw rule alone)", _NO_LEARN, {}),
    "control-random-search": ("control: no learning, both ELMs re-drawn after every fall "
                              "(pure random search over the paper preset's ELMs)",
                              {**_NO_LEARN, **_EVERY_FALL}, {}),
    "control-one-draw": ("control: no learning, no re-drawing (one random ELM per run)",
                         {**_NO_LEARN, "agent.reinit_when_stuck": False}, {}),
    "grad-ac": ("the gradient actor-critic reading (grad-ac preset: action ELM acts by its "
                "sign, evaluation ELM Net(5,8,1) J(s,u) by the eq. 4 TD error, fixed random "
                "hidden layers U[-2, 2], output weights by up to 51 + 101 gradient steps a "
                "step, gamma 0.86, band reward, IM with xi 2, lam 4), both ELMs re-drawn when "
                "the last 6 trials' lengths lie within 100 steps", {}, {}),
    "elm-ac-xi0.5": ("the grad-ac preset at xi 0.5, lam 1 (its first preset)", _XI05, {}),
    "elm-ac-no-restart": ("xi 0.5, lam 1, without re-drawing (one random hidden layer "
                          "per run)", {**_XI05, "agent.reinit_when_stuck": False}, {}),
    "elm-ac-init1": ("xi 0.5, lam 1, hidden weights U[-1, 1] (Si & Wang's range)",
                     {**_XI05, "agent.init_range": 1.0}, {}),
    "elm-ac-init1-no-restart": ("xi 0.5, lam 1, hidden weights U[-1, 1], no re-drawing (the "
                                "first actor-critic reading)",
                                {**_XI05, "agent.init_range": 1.0,
                                 "agent.reinit_when_stuck": False}, {}),
    "elm-ac-restart-d5": ("xi 0.5, lam 1, re-drawn when the last 6 trials lie within 5 "
                          "steps (Si & Wang's released rule)",
                          {**_XI05, "agent.stuck_diff": 5}, {}),
    "elm-ac-redraw-every-6": ("xi 0.5, lam 1, re-drawn after every fall once 6 trials are "
                              "in (random search over ELMs, learning within a trial only)",
                              {**_XI05, "agent.stuck_diff": 1_000_000}, {}),
    "elm-ac-control-no-learning": ("control: the grad-ac preset with learning rates 0 (the "
                                   "re-draw rule alone)", _FROZEN, {}),
    "elm-ac-control-random-search": ("control: the grad-ac nets, no learning, re-drawn after "
                                     "every fall (pure random search)",
                                     {**_FROZEN, "agent.stuck_diff": 1_000_000}, {}),
    "elm-ac-control-one-draw": ("control: the grad-ac nets, no learning, no re-drawing",
                                {**_FROZEN, "agent.reinit_when_stuck": False}, {}),
    "q-reading": ("discrete-action Q reading (q-reading preset): FQI, Q = V + aF, 8 units, "
                  "bang-bang, tau 0.05", {}, {}),
    "solver-online": ("online RLS (OS-ELM) toward the eq. 7 target each step",
                      {"agent.solver": "online"}, {}),
    "solver-lstdq": ("LSTD-Q fixed point instead of FQI sweeps",
                     {"agent.solver": "lstdq", "agent.solver_iters": 3}, {}),
    "head-single": ("Q = first output of Net(5,8,2) at (s, a), F fitted separately",
                    {"agent.q_head": "single"}, {}),
    "no-action-input": ("force only in the a F term, not in the hidden layer",
                        {"agent.action_input_gain": 0.0}, {}),
    "redraw": ("hidden layers re-drawn after each fall, re-solved from the replay",
               {"agent.redraw_on_failure": True}, {}),
    "scale-theta-only": ("inputs scaled to ignore x and x_dot (theta 0.05 rad, theta_dot 0.5)",
                         {"agent.obs_scale": "0.05,0.5,1000,1000"}, {}),
    "three-forces": ("action set {-1, 0, +1} x max force", {"agent.force_levels": "-1,0,1"}, {}),
    "five-forces": ("action set {-1, -0.5, 0, 0.5, 1}, tau 0.01",
                    {"agent.force_levels": "-1,-0.5,0,0.5,1", "agent.temperature": 0.01}, {}),
    "actor-acts": ("the action ELM acts (its force + noise 0.6), not Boltzmann over Q",
                   {"agent.behaviour": "actor", "agent.actor_noise": 0.6}, {}),
    "hidden-32": ("32 hidden units per ELM (outside the paper's structure)",
                  {"agent.n_hidden": 32}, {}),
    "gamma-0.95": ("gamma 0.95 (outside the paper's structure)", {"agent.gamma": 0.95}, {}),
    "gamma-0.98": ("gamma 0.98 (outside the paper's structure)", {"agent.gamma": 0.98}, {}),
}


_GRAD = ("grad-ac", "elm-ac-xi0.5", "elm-ac-no-restart", "elm-ac-init1",
         "elm-ac-init1-no-restart", "elm-ac-restart-d5", "elm-ac-redraw-every-6",
         "elm-ac-control-no-learning", "elm-ac-control-random-search",
         "elm-ac-control-one-draw")
_Q = ("q-reading", "solver-online", "solver-lstdq", "head-single", "no-action-input",
      "redraw", "scale-theta-only", "three-forces", "five-forces", "actor-acts", "hidden-32",
      "gamma-0.95", "gamma-0.98")
#: variant -> the preset it overrides
VARIANT_PRESET = {v: "paper" for v in VARIANTS} | {v: "grad-ac" for v in _GRAD} | {
    v: "q-reading" for v in _Q}

#: the variants a default sweep runs (no overrides), which --from-sweep takes from it
FROM_SWEEP = ("paper", "grad-ac", "q-reading")


def pair_of(name: str) -> tuple[str, str]:
    """The (IM on, IM off) algorithms of a variant."""
    return PAIRS[VARIANT_PRESET[name]]


def base_config(name: str, preset: str | None = None):
    """The preset variant ``name`` overrides: its own (VARIANT_PRESET), or ``preset`` for
    the variants of the paper's learner (``--preset realistic``: the same variants on the
    built robot, with its action set)."""
    from imqelm_jax import config as C

    own = VARIANT_PRESET[name]
    return C.preset(preset if preset and own == "paper" else own)


def run_variant(name: str, n_seeds: int, seed: int, env: str, progress: bool, extra: dict,
                preset: str | None = None):
    from benchmarks.sweep import run_algo
    from imqelm_jax import config as C
    from imqelm_jax import stats

    _, overrides, env_over = VARIANTS[name]
    base = replace(base_config(name, preset), env=env)
    base = C.with_overrides(base, {**overrides, **extra})
    base = replace(base, env_overrides=tuple(env_over.items()))
    out = {"description": VARIANTS[name][0], "overrides": overrides, "algorithms": {}}
    per = {}
    pair = pair_of(name)
    programs: dict = {}  # the pair shares one compiled program (protocol.shared_program)
    for algo, label in zip(pair, ("im", "plain"), strict=True):
        cfg = C.validate(C.for_algo(base, algo))
        summary, per_run, _ = run_algo(cfg, n_seeds, seed, progress=progress,
                                       programs=programs)
        tl = per_run["trial_lengths"].astype(float)
        tl[tl < 0] = np.nan
        summary["mean_trial_length"] = float(np.nanmean(tl))
        summary["algorithm"] = algo
        out["algorithms"][label] = summary  # the IM-on / IM-off side
        per[label] = per_run
    cap = base.protocol.max_failures + 1
    a, b = per["im"], per["plain"]
    out["im_minus_plain"] = stats.paired_difference(
        a["success"], b["success"], np.where(a["success"], a["failures"], cap),
        np.where(b["success"], b["failures"], cap))
    return out


def variant_from_sweep(results: dict, name: str):
    """The variant ``name`` (one of FROM_SWEEP) from a sweep's results.json that ran both
    algorithms of its pair with the default config on the same seeds: the same computation
    as :func:`run_variant`, without running it twice."""
    from imqelm_jax import stats

    algos = results["algorithms"]
    out = {"description": VARIANTS[name][0], "overrides": {}, "algorithms": {},
           "from_sweep": True}
    per = {}
    for algo, label in zip(pair_of(name), ("im", "plain"), strict=True):
        r = dict(algos[algo])
        pr = {k: np.asarray(v) for k, v in r.pop("per_run").items()}
        tl = pr["trial_lengths"].astype(float)
        tl[tl < 0] = np.nan
        r["mean_trial_length"] = float(np.nanmean(tl))
        r["algorithm"] = algo
        out["algorithms"][label] = r
        per[label] = pr
    cap = algos[pair_of(name)[0]]["max_failures"] + 1
    a, b = per["im"], per["plain"]
    out["im_minus_plain"] = stats.paired_difference(
        a["success"], b["success"], np.where(a["success"], a["failures"], cap),
        np.where(b["success"], b["failures"], cap))
    return out


def _fmt(x, d=1):
    return "-" if x is None or not np.isfinite(x) else f"{x:.{d}f}"


def _signed(x, d=1):
    return "-" if x is None or not np.isfinite(x) else f"{x:+.{d}f}"


def markdown(results: dict, n_seeds: int, env: str) -> str:
    lines = [
        "# Learning study: the paper's open choices, measured",
        "",
        f"Generated by `python -m benchmarks.study --seeds {n_seeds} --env {env}`; every "
        "number comes from the runs (see `study.json`). The paper, paper-* and control-* "
        "variants are the paper preset (the closed-form IM-Q-ELM) with the overrides shown, "
        "IM = im-q-elm, plain = q-elm (xi = 0); grad-ac and elm-ac-* are the gradient "
        "actor-critic reading (grad-ac preset; IM = im-elm-ac-grad, plain = elm-ac-grad); "
        "the others are the q-reading preset (IM = im-q-discrete, plain = q-discrete); same "
        "seeds throughout. "
        "Failures and balance time are over successful runs; CI = 95 % bootstrap interval; "
        "the IM - plain falls difference counts a run that never succeeded as "
        "max_failures + 1 falls.",
        "",
        "| variant | what it is | IM success | IM fails median [CI] | IM balance s | "
        "IM mean trial | plain success | plain fails median | plain mean trial | "
        "IM - plain success [CI] | IM - plain fails median [CI] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        im, pl = r["algorithms"]["im"], r["algorithms"]["plain"]
        d = r["im_minus_plain"]
        ci = im["failures_median_ci95"]
        lines.append(
            f"| {name} | {r['description']} | {100 * im['success_rate']:.1f} % | "
            f"{_fmt(im['failures_median'])} [{_fmt(ci[0])}, {_fmt(ci[1])}] | "
            f"{_fmt(im['balance_time_s_median'], 2)} | {_fmt(im['mean_trial_length'], 0)} | "
            f"{100 * pl['success_rate']:.1f} % | {_fmt(pl['failures_median'])} | "
            f"{_fmt(pl['mean_trial_length'], 0)} | "
            f"{100 * d['success_rate_diff']:+.1f} [{100 * d['success_rate_diff_ci95'][0]:+.1f}, "
            f"{100 * d['success_rate_diff_ci95'][1]:+.1f}] | "
            f"{_signed(d.get('failures_median_diff'))} "
            f"[{_signed((d.get('failures_median_diff_ci95') or [None, None])[0])}, "
            f"{_signed((d.get('failures_median_diff_ci95') or [None, None])[1])}] |")
    lines += [
        "",
        "Reading the table: the `control-*` and `elm-ac-control-*` rows learn nothing; they "
        "measure what random ELM draws alone achieve under this protocol and robot, so each "
        "learning row is to be read against the control with the same re-draw rule "
        "(`paper` against `control-no-learning` and `control-random-search`, "
        "`paper-no-restart` against `control-one-draw`; `grad-ac` against "
        "`elm-ac-control-no-learning`, `elm-ac-no-restart` against "
        "`elm-ac-control-one-draw`). For the no-learning controls IM and plain are the same "
        "agent (xi only enters through learning), so their two columns agree.",
        "",
        "The 256-seed studies of the gradient actor-critic and discrete-action Q readings "
        "(run before the closed-form learner, under their old names) are kept in "
        "`docs/history.md`; `python -m benchmarks.study --variants grad-ac,elm-ac-xi0.5,...` "
        "re-runs any of them.",
    ]
    return "\n".join(lines) + "\n"


@outputs.exits_on_write_error  # a full disk: one line naming the file, exit 1
def main(argv=None) -> int:
    from benchmarks.sweep import UsageError, _positive_int, write_json
    from imqelm_jax import config as C

    ap = argparse.ArgumentParser(prog="python -m benchmarks.study", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="256")
    ap.add_argument("--seed", default="0")
    ap.add_argument("--env", default=None,
                    help="environment (default: the preset's; twip unless --preset realistic)")
    ap.add_argument("--preset", default=None,
                    help="start the paper learner's variants from this preset (realistic: "
                         "on the built robot) instead of paper")
    ap.add_argument("--variants", default="all", help="comma-separated names, or 'all'")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="applied to every variant, e.g. protocol.max_failures=100")
    ap.add_argument("--out", default="results/study")
    ap.add_argument("--doc", default="docs/learning.md")
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--render", metavar="STUDY_JSON",
                    help="only rewrite --doc from a (possibly partial) study.json")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--from-sweep", metavar="SWEEP_DIR",
                    help="add the variants a default sweep ran (paper, q-reading) from its "
                         "results.json (same seeds and config) to OUT/study.json and rewrite "
                         "--doc")
    ap.add_argument("--append", action="store_true",
                    help="keep the variants already in OUT/study.json")
    args = ap.parse_args(argv)
    if args.from_sweep:
        import json

        res = json.loads((Path(args.from_sweep) / "results.json").read_text())
        out = Path(args.out).absolute()
        d = json.loads((out / "study.json").read_text())
        for v in FROM_SWEEP:
            if all(a in res["algorithms"] for a in pair_of(v)) and res["n_runs"] == d["n_seeds"]:
                d["variants"][v] = variant_from_sweep(res, v)
        write_json(out / "study.json", d)
        outputs.write_text(args.doc, markdown(d["variants"], d["n_seeds"], d["env"]))
        return 0
    if args.render:
        import json

        d = json.loads(Path(args.render).read_text())
        outputs.write_text(args.doc, markdown(d["variants"], d["n_seeds"], d["env"]))
        return 0
    if args.list:
        for k, (d, o, _) in VARIANTS.items():
            print(f"{k:18s} {d}  {o}")
        return 0
    try:
        if args.preset is not None:
            C.preset(args.preset)  # one line naming the allowed presets
        if args.env is None:
            args.env = C.preset(args.preset).env if args.preset else "twip"
        n = _positive_int("--seeds", args.seeds)
        seed = _positive_int("--seed", args.seed, 0, 2**31 - 1)
        names = list(VARIANTS) if args.variants == "all" else args.variants.split(",")
        for v in names:
            if v not in VARIANTS:
                raise UsageError(f"--variants: unknown variant {v!r}; known: "
                                 + ", ".join(VARIANTS))
        extra = dict(s.split("=", 1) for s in args.set)
        from benchmarks.sweep import start_host_devices

        start_host_devices("all", n)
        for v in names:  # validate every variant before running any
            _, o, _ = VARIANTS[v]
            base = base_config(v, args.preset)
            C.validate(C.with_overrides(replace(base, env=args.env), {**o, **extra}))
    except (C.ConfigError, UsageError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for v in names:
        t0 = time.perf_counter()
        if args.append and (out / "study.json").exists() and not results:
            import json

            results.update(json.loads((out / "study.json").read_text())["variants"])
        results[v] = run_variant(v, n, seed, args.env, not args.quiet, extra, args.preset)
        print(f"{v}: IM {100 * results[v]['algorithms']['im']['success_rate']:.1f} %, "
              f"plain {100 * results[v]['algorithms']['plain']['success_rate']:.1f} % "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
        write_json(out / "study.json", {"n_seeds": n, "env": args.env, "variants": results})
    md = markdown(results, n, args.env)
    Path(args.doc).parent.mkdir(parents=True, exist_ok=True)
    outputs.write_text(args.doc, md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
