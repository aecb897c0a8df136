"""The batch of runs sharded over several devices (``make_runner(..., devices=4)``): padded
to a multiple of the device count (times ``pad_multiple`` runs per device), placed with
``NamedSharding(mesh, P('seeds'))``, every working batch such a multiple, and the padding
dropped from the results. JAX fixes its device count when it starts, so the runs happen in
one subprocess with 4 host devices.

Bit-for-bit equality with one device holds because every device's batch is a multiple of
``protocol.PAD_MULTIPLE`` (8) runs: XLA:CPU rounds a partial vector (and a batch of 1)
differently, and the closed loop amplifies one last bit into a different run. Without the
padding (``pad_multiple=1``) the compaction mechanics are checked on their own."""

import json
import os
import subprocess
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from imqelm_jax import config as C

ROOT = Path(__file__).resolve().parents[2]
FIELDS = ("failures", "steps", "trial_lengths", "success", "beta")

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from imqelm_jax import config as C, protocol as P
    from imqelm_jax import runner as R

    assert jax.device_count() == 4, jax.devices()
    cfg = C.from_dict(json.loads(sys.argv[1]))
    base = jax.random.PRNGKey(7)
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(6))  # 6: not 4k
    out = {}
    runners = {"one": R.make_runner(cfg, devices=1), "four": R.make_runner(cfg, devices=4),
               "bare": R.make_runner(cfg, devices=4, pad_multiple=1)}
    # min_batch=1, no lane padding: the sharded batch (6 runs padded to 8) compacts to 4
    for name, which, min_batch in (("one", "one", 16), ("four", "four", 1),
                                   ("four_again", "four", 1), ("bare", "bare", 1)):
        runner = runners[which]
        seen = []
        def on_chunk(st, i, seen=seen):
            seen.append(int(st.done.shape[0]))
        st = R.run_batch(runner, keys, min_batch=min_batch, on_chunk=on_chunk)
        s = P.summarize_runs(st, cfg, 0.01)
        r = {k: np.asarray(s[k]).tolist()
             for k in ("failures", "steps", "trial_lengths", "success", "done")}
        r["beta"] = np.asarray(st.agent.q.beta).view(np.uint32).tolist()
        r["sizes"] = sorted(runner.compiled)
        r["seen"] = sorted(set(seen))
        r["n_devices"] = runner.n_devices
        out[name] = r
    runner = runners["bare"]
    padded = jax.device_put(R._pad(runner.init(keys), 8), runner.sharding)
    out["pad_done"] = np.asarray(padded.done).tolist()
    stepped = runner.compile_for(padded)(padded, jnp.asarray(0, jnp.int32))
    out["chunk_out_devices"] = len(stepped.done.sharding.device_set)
    out["chunk_out_spec"] = str(stepped.done.sharding.spec)
    out["chunk_out_beta_devices"] = len(stepped.agent.q.beta.sharding.device_set)
    print("RESULT" + json.dumps(out))
""")


@pytest.fixture(scope="module")
def sharded():
    # conftest's small_cfg (function-scoped, so rebuilt here for a module-scoped run), with
    # runs that end at different times, so that the sharded working batch shrinks
    cfg = C.preset("paper")
    cfg = replace(
        cfg,
        protocol=replace(cfg.protocol, success_steps=300, max_failures=60, chunk_steps=64,
                         trace_steps=64, max_steps=20_000, test_trials=0),
    )
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="4", JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                          + " --xla_force_host_platform_device_count=4").strip())
    proc = subprocess.run([sys.executable, "-c", SCRIPT, json.dumps(C.to_dict(cfg))],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT"):])


# slow: four XLA:CPU devices on a 2-core host can miss the in-process collectives'
# 40 s rendezvous when the other test worker holds the cores (the 2-device test
# below keeps sharding in the default run)
@pytest.mark.slow
def test_sharded_batch_is_padded_placed_and_compacted_in_multiples_of_4(sharded):
    one, four, bare = sharded["one"], sharded["four"], sharded["bare"]
    assert one["n_devices"] == 1 and four["n_devices"] == 4 and bare["n_devices"] == 4
    assert one["sizes"] == [8]  # one device: 6 runs padded to 8
    assert four["sizes"] == [32]  # 8 per device; 32 cannot compact below 32
    assert bare["sizes"] == [4, 8], bare["sizes"]  # padded to 8, compacted to 4
    assert sharded["pad_done"] == [False] * 6 + [True] * 2  # padding starts done
    assert sharded["chunk_out_devices"] == 4 and "seeds" in sharded["chunk_out_spec"]
    assert sharded["chunk_out_beta_devices"] == 4
    for r in (one, four, bare):  # the callback and the results see the real runs only
        assert r["seen"] == [6]
        assert len(r["failures"]) == 6 and all(r["done"])


@pytest.mark.slow  # as above
def test_sharded_runs_are_reproducible(sharded):
    for k in FIELDS:
        np.testing.assert_array_equal(np.asarray(sharded["four"][k]),
                                      np.asarray(sharded["four_again"][k]), err_msg=k)


@pytest.mark.slow  # as above
def test_sharded_over_4_devices_matches_1_device_bit_for_bit(sharded):
    for k in FIELDS:
        np.testing.assert_array_equal(np.asarray(sharded["one"][k]),
                                      np.asarray(sharded["four"][k]), err_msg=k)


@pytest.mark.parametrize("value", ["0", "99", "two"])
def test_sweep_rejects_a_bad_device_count(value, capsys):
    from benchmarks import sweep

    assert sweep.main(["--devices", value, "--seeds", "2", "--quiet", "--no-figures"]) == 2
    assert "--devices must be an integer" in capsys.readouterr().err


LOWER_SCRIPT = textwrap.dedent("""
    import sys
    import jax, jax.numpy as jnp
    from imqelm_jax import config as C, protocol as P
    from imqelm_jax import runner as R

    assert jax.device_count() == 2, jax.devices()
    base = C.preset("paper")
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(0), i))(jnp.arange(16))
    for algo in sys.argv[1].split(","):
        runner = R.make_runner(C.for_algo(base, algo), devices=2)
        state = runner.init(keys)
        runner.chunk.lower(runner._spec(state, runner.padded_size(16)),
                           jnp.asarray(0, jnp.int32))
        print("LOWERED", algo)
""")


def test_every_learner_traces_sharded_over_2_devices():
    """Each learner of ``--algos all`` (Brax PPO aside: it is not a protocol learner) traces
    as the sweep runs it on a 2-core machine, sharded over 2 host devices (shard_map wants
    every loop carry that varies over the devices to start varying)."""
    algos = list(C.algo_names())  # --algos all, less brax-ppo
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="2", JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                          + " --xla_force_host_platform_device_count=2").strip())
    proc = subprocess.run([sys.executable, "-c", LOWER_SCRIPT, ",".join(algos)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert [x.split()[1] for x in proc.stdout.splitlines()
            if x.startswith("LOWERED")] == algos


TEST_ROBOT_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from imqelm_jax import config as C, protocol as P
    from imqelm_jax import runner as R

    assert jax.device_count() == 2, jax.devices()
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(0), i))(jnp.arange(32))
    calls = []
    compile_for = R.Runner.compile_for
    def counted(self, st):
        calls.append(self.init is None)
        return compile_for(self, st)
    R.Runner.compile_for = counted
    out = {}
    for name, d in json.loads(sys.argv[1]).items():
        cfg = C.from_dict(d)
        for devices in (1, 2):
            runner = R.make_runner(cfg, devices=devices)
            if runner.frozen is not None and devices == 2:  # ready from the start
                R.precompile_compactions(runner, runner.init(keys), min_batch=8)
                for r in (runner, runner.frozen):
                    for fut in list(r.pending.values()):
                        fut.result()
            calls.clear()
            st = R.run_batch(runner, keys, min_batch=8)
            out[f"{name}/frozen_calls/{devices}"] = sum(calls)
            out[f"{name}/{devices}"] = {
                "failures": np.asarray(st.failures).tolist(),
                "trial_lengths": np.asarray(st.trial_lengths).tolist(),
                "test_falls": np.asarray(st.test.falls).tolist(),
                "beta": np.asarray(st.agent.q.beta).view(np.uint32).tolist()}
    print("RESULT" + json.dumps(out))
""")


@pytest.mark.slow  # the other tests here hold device-count independence
def test_test_trials_on_their_own_robots_match_across_device_counts():
    """A test trial's robot is selected at every step (the training robot's parameters,
    or the test robot's): sharded over 2 devices the runs are the 1-device runs, bit for
    bit, for listed test robots (the robust preset's form), and with
    the test trials in their own program (``protocol.test_program`` "frozen", moved
    between the programs device by device). Without the optimisation barrier in
    ``protocol._advance`` the 1- and 2-device programs rounded the env step differently
    from the third training trial on."""
    base = C.for_algo(C.preset("paper"), "im-q-elm")
    small = dict(success_steps=300, max_failures=40, chunk_steps=256, trace_steps=64,
                 max_steps=12_000, test_trials=3)
    cfgs = {
        "listed": replace(base, protocol=replace(
            base.protocol, test_robots=C.ACCEPTANCE_ROBOTS, **small)),
        "listed-frozen-program": replace(base, protocol=replace(
            base.protocol, test_robots=C.ACCEPTANCE_ROBOTS, test_program="frozen", **small)),
    }
    env = dict(os.environ, JAX_NUM_CPU_DEVICES="2", JAX_PLATFORMS="cpu",
               XLA_FLAGS=(os.environ.get("XLA_FLAGS", "")
                          + " --xla_force_host_platform_device_count=2").strip())
    arg = json.dumps({k: C.to_dict(v) for k, v in cfgs.items()})
    proc = subprocess.run([sys.executable, "-c", TEST_ROBOT_SCRIPT, arg], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads([x for x in proc.stdout.splitlines() if x.startswith("RESULT")][-1][6:])
    for name in cfgs:
        one, two = out[f"{name}/1"], out[f"{name}/2"]
        assert sum(one["test_falls"]) > 0, name  # the test robots were driven
        if "frozen" in name:  # the frozen program ran
            assert out[f"{name}/frozen_calls/2"] > 0, name
        else:
            assert out[f"{name}/frozen_calls/1"] == out[f"{name}/frozen_calls/2"] == 0
        for k in one:
            np.testing.assert_array_equal(np.asarray(one[k]), np.asarray(two[k]),
                                          err_msg=f"{name}: {k}")
