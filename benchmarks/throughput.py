"""Agent-steps per second of the vectorised learning loop, against its limit and its baseline.

    python -m benchmarks.throughput                       # 256 and 1024 seeds, ~2 min, 2 CPUs
    python -m benchmarks.throughput --seeds 256 --steps 2048 --json results/throughput.json
    python -m benchmarks.throughput --profile             # also time a block's parts

Measures, in one process:

(a) the full learning loop: ``protocol.make_runner`` with the ``q-reading`` preset, jit-compiled
    (``lower().compile()``, not timed), then timed chunks (by default one chunk of the
    preset's 4096 steps, so that once-a-chunk work is amortised as in a sweep). So
    that every run stays active while it is timed, ``protocol.max_failures`` is set to the
    number of steps run (a run falls at most once a step, so none is abandoned) and
    ``success_steps`` above it (none succeeds); only real steps are counted (the sum of
    the runs' step counters), and the count of finished runs is checked to be 0. The cost
    of a step does not depend on how full the replay buffer is (fixed-size, masked), so
    the first chunks are representative of a whole run;
(b) the environment alone: a vmapped, jit-compiled ``lax.scan`` rollout of the same TWIP
    dynamics (``envs.twip.step``) under a fixed linear (LQR) policy, reset on a fall: the
    limit for any learner on this robot;
(c) ``benchmarks.numpy_reference``: the same algorithm and protocol in plain NumPy, one
    run, a few thousand steps (best of 3).

On a host with several devices (a CPU-only host is split into one host device per core
before JAX starts, as the sweep does: ``imqelm_jax/host.py``) (a) is also timed sharded
over all of them, printed beside the one-device loop with the ratio between the two
(``sharded`` in the JSON); the targets below stay on the one-device loop.

Prints a table with the ratios (targets, printed and not asserted: the learning loop at
least 100x the NumPy reference and at least 1/10 of the env-only rollout) and, with
``--json FILE``, writes ``learning_steps_per_s`` (a dict per seed count),
``learning_steps_per_s_ref`` (at ``reference_seeds``: 256, or the first seed count when
256 is not measured), ``env_only_steps_per_s``, ``numpy_reference_steps_per_s``,
``speedup_vs_numpy`` and ``fraction_of_env_only`` (at the reference seed count; the
``*_by_seeds`` keys hold every seed count), with the settings and the machine.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import replace

TARGET_SPEEDUP_VS_NUMPY = 100.0
TARGET_FRACTION_OF_ENV_ONLY = 0.1


class UsageError(Exception):
    pass


def parse_args(argv):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.throughput", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="256,1024",
                    help="comma-separated numbers of runs (seeds) for (a) and (b)")
    ap.add_argument("--steps", type=int, default=4096,
                    help="timed learning-loop steps per run (rounded up to whole chunks)")
    ap.add_argument("--chunk-steps", type=int, default=4096,
                    help="steps per jit call of the learning loop (a multiple of solve_every; "
                    "default the Q-reading preset's, so that once-a-chunk work such as "
                    "agent.begin_chunk is amortised as in a real sweep)")
    ap.add_argument("--warmup-chunks", type=int, default=0,
                    help="untimed chunks run after compilation, before timing")
    ap.add_argument("--env-steps", type=int, default=2048,
                    help="steps per env-only rollout (timed 3 times, best kept)")
    ap.add_argument("--numpy-steps", type=int, default=3000,
                    help="steps of the one-run NumPy reference")
    ap.add_argument("--seed", type=int, default=0, help="base PRNG seed")
    ap.add_argument("--profile", action="store_true",
                    help="also time a block's parts (steps, replay write, solve) separately")
    ap.add_argument("--json", default=None, metavar="FILE", help="write the results here")
    return ap.parse_args(argv)


def _seed_counts(text: str) -> list[int]:
    try:
        out = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise UsageError(f"--seeds takes comma-separated integers, got {text!r}") from None
    if not out or any(n < 1 for n in out):
        raise UsageError(f"--seeds must be positive integers, got {text!r}")
    return out


def learning_config(total_steps: int, chunk_steps: int):
    """The Q-reading preset with protocol limits that let no run finish in ``total_steps``."""
    from imqelm_jax import config as C

    cfg = C.preset("q-reading")
    proto = replace(
        cfg.protocol,
        chunk_steps=chunk_steps,
        max_failures=min(100_000, total_steps),  # failures <= steps: never exceeded
        success_steps=max(cfg.protocol.success_steps, total_steps + 1),
        max_steps=max(cfg.protocol.max_steps, total_steps + 1),
    )
    return C.validate(replace(cfg, protocol=proto))


def measure_learning(n_seeds: int, steps: int, chunk_steps: int, warmup_chunks: int,
                     seed: int = 0, devices: int | None = 1) -> dict:
    """(a): agent-steps/s of ``make_runner``'s compiled chunk, timed after compilation, on
    ``devices`` (1: the plain chunk; None: sharded over all local devices, as the sweep
    runs it, padding included)."""
    import jax
    import jax.numpy as jnp

    from imqelm_jax import protocol

    chunk_steps = min(chunk_steps, 64 * -(-steps // 64))  # no longer than asked for
    n_chunks = max(1, -(-steps // chunk_steps))
    cfg = learning_config((n_chunks + warmup_chunks) * chunk_steps, chunk_steps)
    runner = protocol.make_runner(cfg, devices=devices)
    base = jax.random.PRNGKey(seed)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n_seeds))

    t0 = time.perf_counter()
    state = protocol._pad(runner.init(keys), runner.padded_size(n_seeds))  # as run_batch
    if runner.sharding is not None:
        state = jax.device_put(state, runner.sharding)
    chunk = runner.compile_for(state)
    jax.block_until_ready(state.t)
    compile_s = time.perf_counter() - t0

    i = 0
    for _ in range(warmup_chunks):
        state = chunk(state, jnp.asarray(i, jnp.int32))
        i += 1
    jax.block_until_ready(state.t)
    steps_before = int(jnp.sum(state.t))
    t1 = time.perf_counter()
    for _ in range(n_chunks):
        state = chunk(state, jnp.asarray(i, jnp.int32))
        i += 1
    jax.block_until_ready(state.t)
    run_s = time.perf_counter() - t1
    real_steps = int(jnp.sum(state.t)) - steps_before
    return {
        "seeds": n_seeds,
        "devices": runner.n_devices,
        "chunk_steps": chunk_steps,
        "timed_chunks": n_chunks,
        "warmup_chunks": warmup_chunks,
        "timed_agent_steps": real_steps,
        "run_s": run_s,
        "compile_s": compile_s,
        "finished_runs": int(jnp.sum(state.done[:n_seeds])),
        "steps_per_s": real_steps / run_s if run_s > 0 else math.nan,
    }


def _lqr_gain(params):
    import numpy as np
    import scipy.linalg

    from envs import twip

    a, b = (np.asarray(m, np.float64) for m in twip.linear_model(params))
    s = scipy.linalg.solve_continuous_are(a, b, np.diag([10.0, 1.0, 10.0, 1.0]), np.eye(1))
    return -(b.T @ s)[0]  # F = k . obs


def measure_env_only(n_seeds: int, steps: int, seed: int = 0, repeats: int = 3) -> dict:
    """(b): a vmapped, jit-compiled rollout of ``envs.twip.step`` under a fixed linear
    policy, reset to the run's initial state on a fall."""
    import jax
    import jax.numpy as jnp

    from envs import twip

    params = twip.default_params()
    gain = jnp.asarray(_lqr_gain(params), jnp.float32)

    def rollout(key):
        obs0, s0 = twip.reset(key, params)

        def one(carry, _):
            obs, s = carry
            obs2, s2, _, done, _ = twip.step(key, s, gain @ obs, params)
            s2 = jax.tree.map(lambda a, b: jnp.where(done, a, b), s0, s2)
            return (jnp.where(done, obs0, obs2), s2), None

        (obs, _), _ = jax.lax.scan(one, (obs0, s0), None, length=steps)
        return obs

    f = jax.jit(jax.vmap(rollout))
    keys = jax.random.split(jax.random.PRNGKey(seed), n_seeds)
    t0 = time.perf_counter()
    f = f.lower(keys).compile()
    compile_s = time.perf_counter() - t0
    best = math.inf
    for _ in range(repeats):
        t1 = time.perf_counter()
        jax.block_until_ready(f(keys))
        best = min(best, time.perf_counter() - t1)
    return {"seeds": n_seeds, "steps": steps, "run_s": best, "compile_s": compile_s,
            "steps_per_s": n_seeds * steps / best}


def measure_numpy(steps: int, seed: int = 0, repeats: int = 3) -> dict:
    """(c): the one-run NumPy reference (no run finishes: the same limits as (a)); the same
    run ``repeats`` times, the fastest kept (the machine may be shared)."""
    from benchmarks import numpy_reference

    cfg = learning_config(steps, 64)
    runs = [numpy_reference.run(steps, seed, cfg) for _ in range(repeats)]
    r = min(runs, key=lambda r: r["wall_s"])
    return {"steps": r["steps"], "run_s": r["wall_s"], "failures": r["failures"],
            "repeats": repeats, "steps_per_s": r["steps"] / r["wall_s"]}


def profile_block(n_seeds: int, seed: int = 0, repeats: int = 3) -> dict:
    """Times one block's parts at ``n_seeds``: ``solve_every`` steps of ``protocol._step``,
    the replay write (``agent.store``) and the solve (``agent.solve``), each jit-compiled
    alone with its large operands donated or left out of its outputs (so that no copy of the
    replay buffer is timed), plus passes over the buffer on their own: one sweep's
    ``max_a Q(s', a)``, the greedy force at the buffer's states, and a Gram matrix of the
    whole buffer (what ``agent.begin_chunk`` forms once a chunk, where it exists)."""
    import jax
    import jax.numpy as jnp

    from imqelm_jax import agent as A
    from imqelm_jax import protocol

    cfg = learning_config(1 << 16, 64)
    ac = cfg.agent
    _, params = protocol.env_params(cfg)
    runner = protocol.make_runner(cfg)
    base = jax.random.PRNGKey(seed)
    state = runner.init(jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n_seeds)))
    state = runner.chunk(state, jnp.asarray(0, jnp.int32))
    us = jax.random.uniform(jax.random.PRNGKey(seed + 1), (n_seeds, ac.solve_every))
    keys = jax.random.split(jax.random.PRNGKey(seed + 2), n_seeds)

    def block_steps(rs, u):
        def one(rs, u):
            record, rs = protocol._step(rs, u, cfg, params, A)
            return rs, record

        return jax.lax.scan(one, rs, u)

    def solve_betas(ag, k):
        s = A.solve(ag, k, jnp.asarray(True), ac)
        return s.q.beta, s.actor.beta

    levels = jnp.asarray(ac.force_levels, jnp.float32)

    def q_next(ag):  # one sweep's max_a Q(s', a) over the buffer
        return jnp.max(A.phi(ag.replay.h_next, levels, ac) @ A.q_vector(ag.q.beta, ac), axis=1)

    def a_hat(ag):  # the greedy force of eq. 8 at the buffer's states
        return jnp.argmax(A.phi(ag.replay.h_s, levels, ac) @ A.q_vector(ag.q.beta, ac), axis=1)

    def gram(ag):  # the Gram of the whole buffer (begin_chunk's, or every solve's before it)
        rep = ag.replay
        x_sa = A.phi(rep.h_s[jnp.arange(ac.replay_size), rep.action], levels[rep.action], ac)
        return (x_sa * rep.valid[:, None]).T @ x_sa

    f_steps = jax.jit(jax.vmap(block_steps), donate_argnums=0)
    f_store = jax.jit(jax.vmap(lambda ag, rec: A.store(ag, rec, ac)), donate_argnums=0)
    f_solve = jax.jit(jax.vmap(solve_betas))
    parts = {"q_next_one_sweep": jax.jit(jax.vmap(q_next)),
             "greedy_force": jax.jit(jax.vmap(a_hat)),
             "full_gram": jax.jit(jax.vmap(gram))}

    def best_of(fn):
        jax.block_until_ready(fn())
        best = math.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            best = min(best, time.perf_counter() - t0)
        return best

    holder = {"rs": state}

    def run_steps():
        holder["rs"], holder["rec"] = f_steps(holder["rs"], us)
        return holder["rs"].t

    out = {"seeds": n_seeds, "block_steps": ac.solve_every}
    out["steps_s"] = best_of(run_steps)
    rec = holder["rec"]

    def run_store():
        holder["ag"] = f_store(holder.get("ag", holder["rs"].agent), rec)
        return holder["ag"].replay.ptr

    out["store_s"] = best_of(run_store)
    ag = holder["ag"]
    out["solve_s"] = best_of(lambda: f_solve(ag, keys))
    for name, f in parts.items():
        out[f"solve_part_{name}_s"] = best_of(lambda f=f: f(ag))
    total = out["steps_s"] + out["store_s"] + out["solve_s"]
    out["solve_fraction"] = out["solve_s"] / total
    out["steps_only_steps_per_s"] = n_seeds * ac.solve_every / out["steps_s"]
    return out


def _ratio(a, b):
    return a / b if b and math.isfinite(b) and b > 0 else math.nan


def build_results(learning: dict, env_only: dict, numpy_ref: dict, seeds: list[int],
                  sharded: dict | None = None) -> dict:
    """``sharded``: {seeds: (a) over all local devices}, when there are several; the
    targets stay on the one-device loop, against the one-core NumPy reference."""
    ref = 256 if 256 in seeds else seeds[0]
    lr = {str(n): learning[n]["steps_per_s"] for n in seeds}
    env = {str(n): env_only[n]["steps_per_s"] for n in seeds}
    np_rate = numpy_ref["steps_per_s"]
    speed = {k: _ratio(v, np_rate) for k, v in lr.items()}
    frac = {k: _ratio(v, env[k]) for k, v in lr.items()}
    return {
        "reference_seeds": ref,
        "learning_steps_per_s": lr,
        "learning_steps_per_s_ref": lr[str(ref)],
        "env_only_steps_per_s": env[str(ref)],
        "env_only_steps_per_s_by_seeds": env,
        "numpy_reference_steps_per_s": np_rate,
        "speedup_vs_numpy": speed[str(ref)],
        "speedup_vs_numpy_by_seeds": speed,
        "fraction_of_env_only": frac[str(ref)],
        "fraction_of_env_only_by_seeds": frac,
        "targets": {
            "speedup_vs_numpy": TARGET_SPEEDUP_VS_NUMPY,
            "fraction_of_env_only": TARGET_FRACTION_OF_ENV_ONLY,
            "speedup_vs_numpy_met": bool(speed[str(ref)] >= TARGET_SPEEDUP_VS_NUMPY),
            "fraction_of_env_only_met": bool(frac[str(ref)] >= TARGET_FRACTION_OF_ENV_ONLY),
        },
        "sharded": None if not sharded else {
            "devices": next(iter(sharded.values()))["devices"],
            "learning_steps_per_s": {str(n): sharded[n]["steps_per_s"] for n in seeds},
            "speedup_vs_one_device": {str(n): _ratio(sharded[n]["steps_per_s"],
                                                     learning[n]["steps_per_s"])
                                      for n in seeds},
            "details": {str(n): sharded[n] for n in seeds},
        },
        "details": {
            "learning": {str(n): learning[n] for n in seeds},
            "env_only": {str(n): env_only[n] for n in seeds},
            "numpy_reference": numpy_ref,
        },
    }


def format_table(res: dict) -> str:
    rows = [("what", "seeds", "agent-steps/s", "x NumPy", "of env-only")]
    for k, v in res["learning_steps_per_s"].items():
        rows.append(("learning loop (jit, make_runner)", k, f"{v:,.0f}",
                     f"{res['speedup_vs_numpy_by_seeds'][k]:,.1f}x",
                     f"{res['fraction_of_env_only_by_seeds'][k]:.4f}"))
    if res.get("sharded"):
        sh = res["sharded"]
        for k, v in sh["learning_steps_per_s"].items():
            gain = sh["speedup_vs_one_device"][k]
            rows.append((f"  over {sh['devices']} host devices ({gain:.2f}x one device)",
                         k, f"{v:,.0f}",
                         f"{_ratio(v, res['numpy_reference_steps_per_s']):,.1f}x",
                         f"{_ratio(v, res['env_only_steps_per_s_by_seeds'][k]):.4f}"))
    for k, v in res["env_only_steps_per_s_by_seeds"].items():
        rows.append(("env-only rollout (jit, LQR policy)", k, f"{v:,.0f}",
                     f"{_ratio(v, res['numpy_reference_steps_per_s']):,.1f}x", "1"))
    rows.append(("NumPy reference (one run)", "1", f"{res['numpy_reference_steps_per_s']:,.0f}",
                 "1.0x", "-"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if j == 0 else c.rjust(w)
                       for j, (c, w) in enumerate(zip(r, widths, strict=True))) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    t, ref = res["targets"], res["reference_seeds"]
    lines.append("")
    lines.append(f"targets at {ref} seeds: learning loop >= {TARGET_SPEEDUP_VS_NUMPY:.0f}x NumPy: "
                 f"{'met' if t['speedup_vs_numpy_met'] else 'NOT met'} "
                 f"({res['speedup_vs_numpy']:,.1f}x); >= 1/{1 / TARGET_FRACTION_OF_ENV_ONLY:.0f} "
                 f"of env-only: {'met' if t['fraction_of_env_only_met'] else 'NOT met'} "
                 f"({res['fraction_of_env_only']:.4f})")
    return "\n".join(lines)


def format_profile(p: dict) -> str:
    ms = lambda s: f"{1e3 * s:.1f} ms"  # noqa: E731
    parts = ", ".join(f"{k[len('solve_part_'):-2]} {ms(v)}" for k, v in p.items()
                      if k.startswith("solve_part_"))
    return (f"profile at {p['seeds']} seeds, one block of {p['block_steps']} steps: steps "
            f"{ms(p['steps_s'])}, replay write {ms(p['store_s'])}, solve {ms(p['solve_s'])} "
            f"({100 * p['solve_fraction']:.0f} % of the block; alone: {parts}); the steps "
            f"alone run at {p['steps_only_steps_per_s']:,.0f} agent-steps/s")


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    return x


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        seeds = _seed_counts(args.seeds)
        for name in ("steps", "chunk_steps", "env_steps", "numpy_steps"):
            if getattr(args, name) < 1:
                raise UsageError(f"--{name.replace('_', '-')} must be >= 1")
        if args.warmup_chunks < 0:
            raise UsageError("--warmup-chunks must be >= 0")
        if args.chunk_steps % 64:
            raise UsageError("--chunk-steps must be a multiple of agent.solve_every (64)")
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2

    from imqelm_jax import host

    host.use_host_cores(max(seeds))  # as the sweep does: one host device per core
    import jax

    learning, env_only, sharded = {}, {}, {}
    for n in seeds:
        print(f"learning loop, {n} seeds ...", file=sys.stderr, flush=True)
        learning[n] = measure_learning(n, args.steps, args.chunk_steps, args.warmup_chunks,
                                       args.seed)
        if learning[n]["finished_runs"]:
            print(f"warning: {learning[n]['finished_runs']} runs finished while timed",
                  file=sys.stderr)
        if jax.local_device_count() > 1:
            print(f"learning loop, {n} seeds over {jax.local_device_count()} devices ...",
                  file=sys.stderr, flush=True)
            sharded[n] = measure_learning(n, args.steps, args.chunk_steps, args.warmup_chunks,
                                          args.seed, devices=None)
        print(f"env-only rollout, {n} seeds ...", file=sys.stderr, flush=True)
        env_only[n] = measure_env_only(n, args.env_steps, args.seed)
    print("NumPy reference ...", file=sys.stderr, flush=True)
    numpy_ref = measure_numpy(args.numpy_steps, args.seed)

    res = build_results(learning, env_only, numpy_ref, seeds, sharded)
    res["settings"] = {"seeds": seeds, "steps": args.steps, "chunk_steps": args.chunk_steps,
                       "warmup_chunks": args.warmup_chunks, "env_steps": args.env_steps,
                       "numpy_steps": args.numpy_steps, "seed": args.seed, "preset": "q-reading"}
    res["machine"] = {"jax_version": jax.__version__,
                      "devices": [str(d) for d in jax.devices()],
                      "cpu_count": os.cpu_count(),
                      "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg")
                      else None}
    print(format_table(res))
    if args.profile:
        print(f"profiling a block at {seeds[0]} seeds ...", file=sys.stderr, flush=True)
        res["profile"] = profile_block(seeds[0], args.seed)
        print(format_profile(res["profile"]))
    if args.json:
        path = os.path.abspath(args.json)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = path + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(_jsonable(res), fh, indent=1)
        os.replace(tmp, path)
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
