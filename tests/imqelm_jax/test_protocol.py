from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imqelm_jax import config as C
from imqelm_jax import protocol as P
from imqelm_jax import runner as R


def test_run_result_does_not_depend_on_batch_size_or_position(runs, small_cfg):
    # every leaf of the final state, bit for bit: batch sizes 1, 3 and 13 (not multiples of
    # PAD_MULTIPLE), other positions, and a batch that compacts on the way. Without the
    # padding (and with finished runs' Gram matrices touched) this failed on XLA:CPU.
    cfg = replace(small_cfg, protocol=replace(small_cfg.protocol, max_failures=60))
    ref_idx = list(range(13))[::-1]
    _, ref = runs.run(cfg, ref_idx)
    pos = {i: p for p, i in enumerate(ref_idx)}
    for idx in ([0], [5], [4, 0, 9]):
        _, st = runs.run(cfg, idx)
        runs.assert_same(ref, [pos[i] for i in idx], st, list(range(len(idx))))


def test_run_result_does_not_depend_on_batch_size_at_library_sizes(runs):
    # at 128 runs a device XLA:CPU would hand the learner's reductions to YNNPACK, which sums
    # in another order (host.CODEGEN_FLAGS): without the pin, 8 of these 8 rows differed
    # after 64 steps. The paper preset's learner, batch 256 against batch 8, bit for bit.
    from imqelm_jax import host

    assert host.codegen_is_pinned()
    cfg = C.for_algo(C.preset("paper"), "im-q-elm")
    cfg = replace(cfg, protocol=replace(cfg.protocol, chunk_steps=64))
    runner = R.make_runner(cfg)
    keys = runs.keys(range(256))
    out = []
    for n in (8, 256):
        st = runner.init(keys[:n])
        st = runner.chunk(st, jnp.asarray(0, jnp.int32))
        out.append(runs.rows(st, list(range(8))))
    assert float(np.abs(np.asarray(st.agent.q.beta)).sum()) > 0  # something was learned
    for a, b in zip(*out, strict=True):
        np.testing.assert_array_equal(a, b)


def test_unpadded_runner_changes_nothing_else(runs, small_cfg):
    runner = R.make_runner(small_cfg, pad_multiple=1)
    st = R.run_batch(runner, runs.keys([2, 0, 1]))
    assert sorted(runner.compiled) == [3] and st.done.shape == (3,)
    with np.testing.assert_raises(ValueError):
        R.make_runner(small_cfg, pad_multiple=0)


def test_finished_runs_are_masked(runs, small_cfg):
    runner = R.make_runner(small_cfg)
    st = R.run_batch(runner, runs.keys([0, 1]))
    assert bool(jnp.all(st.done))
    again = runner.chunk(jax.tree.map(jnp.copy, st), jnp.asarray(999, jnp.int32))
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)


def test_protocol_bookkeeping(runs, small_cfg):
    s, st = runs.run(small_cfg, [0, 1, 2])
    p = small_cfg.protocol
    for i in range(3):
        tl = s["trial_lengths"][i]
        run = tl[tl >= 0]
        assert run.sum() == s["steps"][i]  # every step belongs to a recorded trial
        if s["success"][i]:
            assert run[-1] == p.success_steps and s["failures"][i] == run.size - 1
            assert 0 <= s["balance_time_s"][i] <= p.success_steps * 0.01
        else:
            assert s["failures"][i] == p.max_failures + 1


def test_nan_state_is_a_counted_failure_not_propagated(runs, small_cfg):
    cfg = replace(small_cfg, env_overrides=(("dt", 1e6),))  # the integrator blows up
    s, st = runs.run(cfg, [0, 1])
    assert (s["nonfinite_failures"] > 0).all()
    for leaf in jax.tree.leaves((st.obs, st.env_state, st.agent.q.beta)):
        assert bool(jnp.all(jnp.isfinite(leaf)))


def _paper_small(test_trials, test_robots=()):
    cfg = C.preset("paper")
    return replace(cfg, protocol=replace(cfg.protocol, success_steps=300, max_failures=40,
                                         chunk_steps=256, trace_steps=64, max_steps=60_000,
                                         test_trials=test_trials, test_robots=test_robots))


def test_success_test_off_leaves_the_run_state_as_it_was(runs):
    runner = R.make_runner(_paper_small(0))
    assert runner.init(runs.keys([0])).test is None  # no leaves: checkpoints unchanged


@pytest.mark.parametrize("test_robots,program",
                         [((), "learning"),
                          ((1.0, 1.0, 0.7, 1.0, 1.0, 0.7, 1.0, 1.3), "learning"),
                          ((1.0, 1.0, 0.7, 1.0, 1.0, 0.7, 1.0, 1.3), "frozen")],
                         ids=["training-robot", "listed", "listed-frozen-program"])
def test_success_test_trains_as_without_it_until_the_first_pass_then_tests_frozen(runs,
        test_robots, program):
    idx = list(range(12))
    plain, _ = runs.run(_paper_small(0), idx)
    # listed: test trial j on robot j mod 2 of the list (R -30 %; L -30 % and friction +30 %)
    cfg = _paper_small(2, test_robots=test_robots)
    cfg = replace(cfg, protocol=replace(cfg.protocol, test_program=program))
    tested, st = runs.run(cfg, idx)
    p = cfg.protocol
    assert plain["success"].any() and tested["success"].any()
    from envs import twip
    from imqelm_jax import robustness

    params = twip.default_params()
    act = robustness.policy(cfg.algo, cfg.agent)
    frozen = jax.jit(lambda a, s0, prm: robustness.rollout(act, a, s0, prm, p.success_steps))
    falls_in_test = []
    for i in range(len(idx)):
        f0 = plain["failures"][i]
        if plain["success"][i] and not test_robots:
            # the same trials up to the first training trial that lasts success_steps
            # (with test robots, the robot's parameters are values the step computes, not
            # constants XLA folds in: the same run in law, not to the last bit)
            np.testing.assert_array_equal(tested["trial_lengths"][i, :f0 + 1],
                                          plain["trial_lengths"][i, :f0 + 1])
            assert tested["failures"][i] >= f0
        if not tested["success"][i]:
            continue
        tl = tested["trial_lengths"][i]
        run = tl[tl >= 0]
        # the recorded trials are the training trials, one per fall of the run: a test
        # trial's fall is recorded as the training trial that began the test
        # (success_steps long), its own steps are the rest of the run's steps
        assert run[-1] == p.success_steps and run.size == tested["failures"][i] + 1
        falls_in_test.append(int((run[:-1] == p.success_steps).sum()))
        assert tested["test_falls"][i] == falls_in_test[-1]
        assert tested["steps"][i] >= run.sum() + p.test_trials * p.success_steps
        # the frozen controller the run ends with balances the test trials it passed
        agent = jax.tree.map(lambda x, i=i: x[i], st.agent)
        started = int(st.test.started[i])
        key = runs.keys([idx[i]])[0]
        for j in range(started - p.test_trials, started):
            _, s0 = twip.reset(jax.random.fold_in(jax.random.fold_in(key, 6), j), params)
            robot = params
            if test_robots:
                robot = P.listed_test_robot(j, cfg, params)
                want = twip.scaled_params(params, *test_robots[4 * (j % 2):4 * (j % 2) + 4])
                assert float(robot.R) == pytest.approx(float(want.R))
                assert float(robot.L) == pytest.approx(float(want.L))
                assert float(robot.f_w) == pytest.approx(float(want.f_w))
            assert not bool(frozen(agent, s0, robot).fell)
    assert max(falls_in_test) > 0  # some frozen controller failed a test and trained on


def test_success_test_result_does_not_depend_on_batch_position(runs):
    cfg = _paper_small(1)
    ref_idx = [5, 3, 0, 1]
    _, ref = runs.run(cfg, ref_idx)
    _, st = runs.run(cfg, [0, 5])
    runs.assert_same(ref, [2, 0], st, [0, 1])


@pytest.fixture
def block_solving(monkeypatch):
    """A learner with a block solve: the closed-form learner whose solve, at the end of
    every block, scales the action ELM's output weights by 1.0001 where it is active,
    registered as ``test-block-solve``."""
    from imqelm_jax import algorithms, imqelm

    def solve(st, key, active, cfg):
        del key, cfg
        beta = jnp.where(active, st.actor.beta * 1.0001, st.actor.beta)
        return st._replace(actor=st.actor._replace(beta=beta))

    algorithms.names()  # the built-in ones first
    alg = algorithms.get("im-q-elm")
    monkeypatch.setitem(algorithms._REGISTRY, "test-block-solve", alg._replace(
        name="test-block-solve", learner=imqelm.LEARNER._replace(name="test.block",
                                                                 solve=solve)))
    return "test-block-solve"


def test_success_test_freezes_a_block_solving_learner(runs, block_solving):
    """A learner that solves at the end of every block: during a test trial that solve
    may not change the controller (the protocol passes the solve its runs in a test as
    inactive)."""
    cfg = replace(C.preset("paper"), algo=block_solving)
    # chunks of one block: a test trial spans several chunks
    cfg = replace(cfg, protocol=replace(cfg.protocol, success_steps=300, max_failures=40,
                                        chunk_steps=64, trace_steps=64, max_steps=40_000,
                                        test_trials=2))
    runner = R.make_runner(cfg)
    st = runner.init(runs.keys(list(range(8))))
    frozen_seen = 0
    for i in range(cfg.protocol.max_steps // 64):
        before = st
        st = runner.chunk(jax.tree.map(jnp.copy, st), jnp.asarray(i, jnp.int32))
        # a run that was in the same test trial for the whole chunk: the same ELMs
        whole = np.asarray(before.test.on & st.test.on
                           & (st.test.started == before.test.started)
                           & (st.failures == before.failures) & ~before.done)
        for r in np.nonzero(whole)[0]:
            frozen_seen += 1
            for a, b in zip(jax.tree.leaves((before.agent.q, before.agent.actor)),
                            jax.tree.leaves((st.agent.q, st.agent.actor)), strict=True):
                np.testing.assert_array_equal(np.asarray(a)[r], np.asarray(b)[r])
        if bool(jnp.all(st.done)):
            break
    assert frozen_seen > 0


@pytest.mark.parametrize("im,plain", [("im-q-elm", "q-elm"), pytest.param(
    "im-elm-ac-grad", "elm-ac-grad", marks=pytest.mark.slow)])
def test_plain_ablation_in_its_im_twins_program_gives_the_same_runs(runs, im, plain):
    """protocol.shared_program: the plain form run as the IM form's program with xi traced
    at 0 (and the IM form with its own xi traced) gives every run's result, traces and
    weights bit for bit, so the sweep compiles one program for the pair."""
    base = _paper_small(1)
    idx = np.arange(8)
    for algo in (im, plain):
        cfg = C.for_algo(base, algo)
        prog, hyper = P.shared_program(cfg)
        assert prog.agent.intrinsic and hyper["xi"] == (cfg.agent.xi if algo == im else 0.0)
        assert P.program_key(prog) == P.program_key(P.shared_program(C.for_algo(base, im))[0])
        _, own = runs.run(cfg, idx)
        runner = R.make_runner(prog)
        keys = runs.keys(idx)
        st = R.run_batch(runner, keys, state=runner.init(
            keys, {k: np.full(len(idx), v, np.float32) for k, v in hyper.items()}))
        assert np.asarray(own.success).any() and np.asarray(own.failures).any()
        runs.assert_same(own._replace(hyper={}), idx, st._replace(hyper={}), idx)


def test_algorithms_without_the_declaration_share_no_program():
    assert P.shared_program(C.for_algo(C.preset("paper"), "ase-ace")) is None


@pytest.mark.parametrize("history, redrawn", [((15000, 15000), True), ((194, 15000), False)])
def test_a_failed_test_asks_the_stall_rule(runs, history, redrawn):
    """A test trial that falls is a fall of the run; the draw is re-drawn when the stall
    rule holds on its training trials, so that a draw whose frozen controller fails its
    tests again and again (it balances only with its exploration noise) is not trained on
    to ``max_steps``: after two failed tests in a row the history holds two passed
    training trials (the paper preset: 2 trials within 200 steps)."""
    from envs import twip
    from imqelm_jax import algorithms

    cfg = _paper_small(1)
    cfg = replace(cfg, protocol=replace(cfg.protocol, success_steps=15000))
    lib = algorithms.get(cfg.algo).learner
    rs = P.init_run(runs.keys([0])[0], cfg)
    y = twip.to_vector(rs.env_state).at[0].set(0.5)  # past the 12 degree threshold
    rs = rs._replace(env_state=twip.from_vector(y, 0), trial_t=jnp.asarray(37, jnp.int32),
                     test=rs.test._replace(on=jnp.asarray(True),
                                           started=jnp.asarray(1, jnp.int32)),
                     agent=rs.agent._replace(lengths=jnp.asarray(history, jnp.int32)))
    _, params = P.env_params(cfg)
    _, new, (reset, need_redraw) = P._advance(rs, jnp.float32(0.5), cfg, params, lib)
    assert bool(reset) and int(new.failures) == 1 and int(new.test.falls) == 1
    assert not bool(new.test.on)  # training resumes
    assert bool(need_redraw) == redrawn


# --- test trials in a program of their own (protocol.test_program "frozen"; its runs are
# test_runner.py's) ------------------------------------------------------------------------

def _frozen_program_cfg():
    base = _paper_small(4)
    return replace(base, protocol=replace(base.protocol, chunk_steps=512,
                                          test_program="frozen"))


@pytest.mark.parametrize("change,msg", [
    (dict(test_trials=0), "test_trials"),
    (dict(trace_steps=301), "trace_steps"),
    (dict(test_program="fast"), "test_program"),
])
def test_frozen_test_program_is_refused_where_it_cannot_run(change, msg):
    cfg = _frozen_program_cfg()
    bad = replace(cfg, protocol=replace(cfg.protocol, **change))
    with pytest.raises(C.ConfigError, match=msg):
        C.validate(bad)


def test_frozen_test_program_needs_a_learner_without_block_work(block_solving):
    cfg = replace(_frozen_program_cfg(), algo=block_solving)
    with pytest.raises(C.ConfigError, match="test_program 'frozen' needs a learner"):
        C.validate(cfg)
    assert R.make_runner(replace(cfg, protocol=replace(
        cfg.protocol, test_program="learning"))).frozen is None
