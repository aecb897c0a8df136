"""imqelm_jax.runner: compaction, the frozen program's schedule and the compiles leave
every run as it is; a program two runners hold is compiled once a process."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imqelm_jax import config as C
from imqelm_jax import protocol as P
from imqelm_jax import runner as R


def test_compaction_of_finished_runs_changes_no_result(runs, small_cfg):
    # runs that end at different times, so that the working batch shrinks
    small_cfg = replace(small_cfg, protocol=replace(small_cfg.protocol, max_failures=60))
    runner = R.make_runner(small_cfg)
    keys = runs.keys(list(range(30)))  # padded to 32, which compacts to 8
    plain = P.summarize_runs(R.run_batch(runner, keys, compact=False), small_cfg, 0.01)
    seen = []
    packed = R.run_batch(runner, keys, compact=True, min_batch=8,
                         on_chunk=lambda st, i: seen.append(int(st.done.shape[0])))
    packed = P.summarize_runs(packed, small_cfg, 0.01)
    assert set(seen) == {30}  # the callback always sees the whole batch, real runs only
    assert len(runner.compiled) > 1  # the working batch did shrink
    # to the sizes precompile_compactions compiles ahead
    assert sorted(runner.compiled) == sorted([32, *R.compaction_sizes(runner, 30, 8)])
    for k in ("failures", "steps", "trial_lengths", "success", "balance_time_s"):
        np.testing.assert_array_equal(plain[k], packed[k])


def test_compacted_batch_resumes_from_a_chunk_to_the_same_runs(runs, small_cfg):
    """After a compaction the whole batch ``on_chunk`` sees is merged in place from the
    working batch: a copy of it taken in the tail is a checkpoint that run_batch resumes
    to the uninterrupted result, and the finished runs in every chunk's state are the
    final ones."""
    # trials of 1000 steps: runs still learning when the batch first compacts
    small_cfg = replace(small_cfg, protocol=replace(small_cfg.protocol, max_failures=60,
                                                    success_steps=1000))
    runner = R.make_runner(small_cfg)
    keys = runs.keys(list(range(30)))
    kept, finished = {}, []

    def on_chunk(st, i):
        finished.append(jax.tree.map(np.asarray, (np.asarray(st.done), st.failures,
                                                  st.trial_lengths)))
        if len(runner.compiled) > 1 and "state" not in kept:  # the tail, compacted
            kept["state"], kept["i"] = jax.tree.map(jnp.copy, st), i

    whole = R.run_batch(runner, keys, min_batch=8, on_chunk=on_chunk)
    assert "state" in kept and not bool(np.asarray(kept["state"].done).all())
    resumed = R.run_batch(R.make_runner(small_cfg), keys, state=kept["state"],
                          start_chunk=kept["i"], min_batch=8)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for done, failures, lengths in finished:
        np.testing.assert_array_equal(failures[done], np.asarray(whole.failures)[done])
        np.testing.assert_array_equal(lengths[done], np.asarray(whole.trial_lengths)[done])


def test_compaction_sizes_are_the_quarters_down_to_min_batch(runs, small_cfg):
    runner = R.make_runner(small_cfg)
    assert R.compaction_sizes(runner, 256) == [64, 16]
    assert R.compaction_sizes(runner, 1024) == [256, 64, 16]
    assert R.compaction_sizes(runner, 63) == [16]  # padded to 64 = 4 x min_batch
    assert R.compaction_sizes(runner, 56) == []
    assert R.compaction_sizes(runner, 30, 8) == [8]
    st = runner.init(runs.keys(list(range(8))))
    R.precompile_compactions(runner, R._pad(st, 64))
    assert sorted(runner.pending) == [16]
    assert runner.compile_for(R._pad(st, 16)) is not None and sorted(runner.compiled) == [16]


def test_precompiled_size_is_the_one_compile_for_returns(runs, small_cfg):
    runner = R.make_runner(small_cfg)
    st = runner.init(runs.keys(list(range(8))))
    runner.precompile(st, 16)
    assert 16 in runner.pending and 16 not in runner.compiled
    big = R._pad(st, 16)
    fut = runner.pending[16]
    assert runner.compile_for(big) is fut.result()
    assert runner.pending == {} and sorted(runner.compiled) == [16]
    runner.precompile(big, 16)  # already compiled: nothing started
    assert runner.pending == {}


def _frozen_program_cfg(algo="im-q-elm"):
    # four test trials, the last on a robot that fails some controllers
    base = C.for_algo(C.preset("paper"), algo)
    return replace(base, protocol=replace(
        base.protocol, success_steps=300, max_failures=40, trace_steps=64, test_trials=4,
        test_robots=C.ACCEPTANCE_ROBOTS[:12] + (1.0, 1.0, 0.5, 1.0), chunk_steps=512,
        max_steps=20_000, test_program="frozen"))


def _counting(monkeypatch):
    calls = []
    compile_for = R.Runner.compile_for
    monkeypatch.setattr(R.Runner, "compile_for", lambda self, st: calls.append(
        (self.init is None, int(st.done.shape[0]))) or compile_for(self, st))
    return calls


@pytest.mark.parametrize("algo", ["im-q-elm", pytest.param("im-elm-ac-grad",
                                                           marks=pytest.mark.slow)])
def test_frozen_test_program_runs_do_not_depend_on_the_schedule(runs, algo, monkeypatch):
    """With the test trials in their own program, runs pass between the two programs and
    wait out parts of chunks; which program runs when depends on the batch, on compaction
    and on when a compile finishes, but no run's result does: every leaf of the final
    state is the same with the frozen program ready from the start, ready when its
    background compile finishes, without compaction, and for a few of the runs alone."""
    cfg = _frozen_program_cfg(algo)
    idx = list(range(16))
    runner = R.make_runner(cfg)
    assert runner.frozen is not None
    R.precompile_compactions(runner, runner.init(runs.keys(idx)), min_batch=4)
    for r in (runner, runner.frozen):
        for fut in list(r.pending.values()):
            fut.result()
    calls = _counting(monkeypatch)
    ready = R.run_batch(runner, runs.keys(idx), min_batch=4)
    assert any(frozen for frozen, _ in calls) and (False, 8) in calls, calls
    assert int(ready.test.falls.sum()) > 0 and bool(ready.success.any())
    others = [R.run_batch(R.make_runner(cfg), runs.keys(idx), min_batch=4)]
    if algo == "im-q-elm":
        others.append(R.run_batch(R.make_runner(cfg), runs.keys(idx), compact=False))
    for st in others:
        for a, b in zip(jax.tree.leaves(ready), jax.tree.leaves(st), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    if algo == "im-q-elm":
        alone = R.run_batch(R.make_runner(cfg), runs.keys([3, 11, 12]))
        runs.assert_same(ready, [3, 11, 12], alone, [0, 1, 2])


def _committing_cfg():
    # the paper preset's commit, early enough for these short trials (after the trace)
    cfg = _frozen_program_cfg()
    return replace(cfg, agent=replace(cfg.agent, commit_after=120))


@pytest.mark.parametrize("tilt", [0.0, 0.5], ids=["balancing", "falling"])
def test_a_committed_training_step_is_the_same_in_the_frozen_program(runs, tilt):
    """Past ``commit_after`` a training step neither explores nor learns: the frozen
    program's step (greedy force, the agent's skip_step) gives the learning program's
    state bit for bit, each compiled on its own, a fall (end of trial, re-draw mask)
    included."""
    from envs import twip
    from imqelm_jax import algorithms

    cfg = _committing_cfg()
    lib = algorithms.get(cfg.algo).learner
    _, params = P.env_params(cfg)
    rs = P.init_run(runs.keys([5])[0], cfg)
    y = twip.to_vector(rs.env_state).at[0].set(0.02 + tilt)
    t = jnp.asarray(200, jnp.int32)
    env_state = twip.from_vector(y, 0)
    rs = rs._replace(env_state=env_state, obs=twip.observe(env_state), t=t, trial_t=t,
                     agent=rs.agent._replace(t=t, trial_t=t))
    assert bool(P.frozen_now(rs, cfg, lib)) and not bool(rs.test.on)
    assert not bool(P.frozen_now(rs._replace(t=jnp.asarray(63, jnp.int32)), cfg, lib))
    assert not bool(P.frozen_now(rs._replace(agent=rs.agent._replace(
        trial_t=jnp.asarray(119, jnp.int32))), cfg, lib))

    def step(phase):
        return jax.jit(lambda r: P._advance(r, jnp.float32(0.3), cfg, params, lib,
                                            phase)[1:])(rs)

    (learn, masks_l), (frozen, masks_f) = step(None), step("test")
    assert bool(masks_l[0]) == (tilt > 0)  # the fall is seen
    for a, b in zip(jax.tree.leaves((learn, masks_l)), jax.tree.leaves((frozen, masks_f)),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert int(frozen.agent.t) == 201
    # and the learning program leaves a committed run as it is (it waits)
    waited, _ = step("learn")
    for a, b in zip(jax.tree.leaves(waited), jax.tree.leaves(rs), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow  # the step itself: test_a_committed_training_step_is_the_same_...
def test_committed_training_steps_run_in_the_frozen_program_to_the_same_runs(runs):
    """With ``commit_after``, the rest of a long training trial moves to the frozen
    program too: some run is there outside a test trial after a chunk, and every leaf of
    the final state is the one the single learning program gives, with or without
    compaction."""
    cfg = _committing_cfg()
    idx = list(range(16))
    runner = R.make_runner(cfg)
    seen = []
    split = R.run_batch(runner, runs.keys(idx), min_batch=4, on_chunk=lambda st, i: seen.append(
        bool(np.any(np.asarray(runner.frozen_now(st)) & ~np.asarray(st.test.on)
                    & ~np.asarray(st.done)))))
    assert any(seen)
    whole = R.run_batch(R.make_runner(cfg), runs.keys(idx), compact=False)
    one = R.run_batch(R.make_runner(replace(cfg, protocol=replace(
        cfg.protocol, test_program="learning"))), runs.keys(idx), min_batch=4)
    assert bool(one.success.any()) and int(one.test.falls.sum()) > 0
    for st in (whole, one):
        for a, b in zip(jax.tree.leaves(split), jax.tree.leaves(st), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_frozen_test_program_resumes_from_a_chunk_to_the_same_runs(runs):
    """A checkpoint is the whole batch after a chunk, runs of both programs in it, some
    waiting: run_batch from it ends where the uninterrupted run ends."""
    cfg = _frozen_program_cfg()
    keys = runs.keys(list(range(16)))
    runner = R.make_runner(cfg)
    kept = {}

    def on_chunk(st, i):
        # the first chunk after which a test trial is on or has been (and runs go on)
        if "state" not in kept and (bool(st.test.on.any()) or int(st.test.started.sum())):
            kept["state"], kept["chunk"] = jax.tree.map(jnp.copy, st), i

    whole = R.run_batch(runner, keys, min_batch=4, on_chunk=on_chunk)
    assert "state" in kept and not bool(np.all(np.asarray(kept["state"].done)))
    resumed = R.run_batch(R.make_runner(cfg), keys, state=kept["state"],
                          start_chunk=kept["chunk"], min_batch=4)
    for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(resumed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("case", ["pays", pytest.param("does-not-pay", marks=pytest.mark.slow),
                                  pytest.param("already-compiled", marks=pytest.mark.slow)])
def test_auto_compaction_compiles_smaller_sizes_only_where_they_pay(runs, case, small_cfg,
                                                                    monkeypatch):
    """``run_batch(compact="auto")`` (the sweep's): after the first chunk it weighs the
    chunk's time against the recorded compile (``compaction_pays``, here forced); where it
    does not pay, the batch stays at its size unless a smaller one is compiled already
    (a plain twin's). Either way every leaf of every run is the uncompacted run's."""
    cfg = replace(small_cfg, protocol=replace(small_cfg.protocol, max_failures=40))
    idx = list(range(16))
    monkeypatch.setattr(R, "compaction_pays", lambda chunk_s, compile_s: case == "pays")
    runner = R.make_runner(cfg)
    if case == "already-compiled":
        runner.compile_for(runner.init(runs.keys(idx[:8])))
    calls = _counting(monkeypatch)
    auto = R.run_batch(runner, runs.keys(idx), compact="auto", min_batch=2)
    assert runner.compile_s[16] > 0  # the full size's compile, recorded
    assert (min(b for _, b in calls) == 8) == (case != "does-not-pay"), calls
    whole = R.run_batch(R.make_runner(cfg), runs.keys(idx), compact=False)
    for a, b in zip(jax.tree.leaves(auto), jax.tree.leaves(whole), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_compaction_pays_where_a_chunk_is_dear_against_its_compile():
    assert R.compaction_pays(1.7, 6.6) and R.compaction_pays(1.1, 5.2)  # im-q-elm, grad
    assert not R.compaction_pays(0.35, 5.0)  # random-search, cold
    assert R.compaction_pays(0.35, 1.6)  # random-search, its compile a cache read


def test_a_compile_read_from_the_cache_is_weighed_at_the_compile_it_saved():
    """``Runner.compile_s`` (what ``compact="auto"`` weighs a compacted size's compile by)
    adds the compile time a persistent-cache hit reports it saved, so that a warm job
    decides as a cold one does (a compacted size may not be in the cache: a first warm
    sweep once compiled random-search's cold, 9.8 s of run against 2.5); an event
    of another compile than the runner's is not counted."""
    class Lowered:
        def compile(self):
            jax.monitoring.record_event_duration_secs(R.CACHE_SAVED_EVENT, 5.0)
            return "executable"

    class Chunk:
        def lower(self, spec, i):
            return Lowered()

    runner = R.Runner(init=None, chunk=Chunk(), cfg=None, compiled={}, compile_s={})
    spec = jax.ShapeDtypeStruct((16,), jnp.float32)
    assert runner._compile(spec) == "executable"
    assert 5.0 <= runner.compile_s[16] < 6.0
    jax.monitoring.record_event_duration_secs(R.CACHE_SAVED_EVENT, 7.0)  # outside
    runner._compile(jax.ShapeDtypeStruct((8,), jnp.float32))
    assert 5.0 <= runner.compile_s[8] < 6.0


def test_compaction_sizes_stop_where_the_padding_allows_nothing_smaller(small_cfg):
    # a min_batch under the padding used to loop for ever (8 // 4 padded back to 8)
    runner = R.make_runner(small_cfg)
    assert R.compaction_sizes(runner, 16, min_batch=4) == [8]
    assert R.compaction_sizes(runner, 8, min_batch=1) == []


def test_the_same_init_program_is_compiled_once_across_runners(small_cfg):
    """``random-search``'s init is ``im-q-elm``'s program under another closure: the second
    runner reuses the first's executable (no second compile, no read-back from the
    persistent cache) and gives the same state."""
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(5), i))(jnp.arange(8))
    xi = {"xi": np.full(8, 0.5, np.float32)}
    a = R.make_runner(small_cfg, devices=1).init(keys, xi)
    before = len(R._PROGRAMS)
    b = R.make_runner(C.for_algo(small_cfg, "random-search"), devices=1).init(keys, xi)
    assert len(R._PROGRAMS) == before
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # another program (a batch of 16, past the padding to 8) is compiled anew
    more = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(5), i))(jnp.arange(16))
    R.make_runner(small_cfg, devices=1).init(more, {"xi": np.full(16, 0.5, np.float32)})
    assert len(R._PROGRAMS) == before + 1
