"""The sequential NumPy reference of the closed-form learner (benchmarks/numpy_imqelm.py)
against ``imqelm_jax.imqelm``: the same weights fed the same transitions give the same
weights, and a short protocol run works and is a function of its seed."""

import dataclasses
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import numpy_imqelm as N
from imqelm_jax import imqelm as I
from imqelm_jax.config import ProtocolConfig


def _hidden(st) -> N.Hidden:
    f = lambda a: np.asarray(a, np.float64)  # noqa: E731
    return N.Hidden(f(st.q.w), f(st.q.b), f(st.actor.w), f(st.actor.b), f(st.actor.beta[:, 0]))


CONFIGS = {
    "paper": {},
    "plain-rl": {"intrinsic": False},
    "rls-critic-greedy-max": {"critic": "rls", "actor_target": "greedy", "bootstrap": "max"},
    "three-levels-no-mirror": {"force_levels": (-1.0, 0.0, 1.0), "mirror": False},
    # the action ELM on its own, wider input scale (the evaluation ELM keeps obs_scale),
    # and on obs_scale (empty), whatever the preset's default
    "actor-obs-scale": {"actor_obs_scale": (0.1, 1.0, 1.0, 1.0)},
    "actor-on-obs-scale": {"actor_obs_scale": ()},
    # trials of about 10 steps here: most steps after the 4th of a trial are not learned
    "commit-after": {"commit_after": 4},
    # F within the deadband is not followed (its part beyond it is)
    "actor-deadband": {"actor_deadband": 0.05},
    "actor-deadband-greedy": {"actor_deadband": 0.05, "actor_target": "greedy"},
    "actor-deadband-rls": {"actor_deadband": 0.02, "critic": "rls"},
    "lstd-lambda": {"critic_lambda": 0.5},
    "lstd-lambda-no-mirror": {"critic_lambda": 0.9, "mirror": False},
    # the robot-as-built preset's: a* clipped nearer the level set, the rate's cost
    "clip-and-rate-cost": {"actor_clip": 0.3, "rate_cost": 0.5,
                           "force_levels": tuple(round(0.025 * i, 3) for i in range(-10, 11))},
}


@pytest.mark.parametrize("x64", [False, True], ids=["float32", "float64"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_update_matches_imqelm_observe(name, x64, transitions):
    # no re-draw: its random layers come from different generators on the two sides
    cfg = dataclasses.replace(I.IMQELMConfig(), reinit_when_stuck=False, **CONFIGS[name])
    with jax.enable_x64(x64):
        dt = jnp.float64 if x64 else jnp.float32
        st = I.init(jax.random.PRNGKey(3), cfg)
        st = jax.tree.map(lambda a: a.astype(dt) if a.dtype == jnp.float32 else a, st)
        ag = N.Agent(cfg, _hidden(st))
        yes = jnp.asarray(True)
        observe = jax.jit(lambda s, o, a, r, n, d: I.observe(s, o, a, r, n, d, yes, cfg)[0])
        fail = jax.jit(lambda s: I.on_failure(s, yes, cfg))
        for obs, a, r, nxt, term in transitions(cfg, 50):
            st = observe(st, jnp.asarray(obs, dt), jnp.asarray(a), jnp.asarray(r, dt),
                         jnp.asarray(nxt, dt), jnp.asarray(term))
            ag.observe(obs, a, r, nxt, term)
            if term:  # the noise decays per fall, which moves abar
                st, _ = fail(st), ag.on_failure()
    # float64: abar's one-erf CDF (absolute error ~1e-7) against math.erf, which
    # LSTD(lambda)'s trace carries over a trial's steps (a logic error is 1e-2 or more)
    rtol = 1e-5 if x64 else 1e-4
    for got, want in ((st.q.beta, ag.q_beta), (st.actor.beta[:, 0], ag.a_beta),
                      (st.q_rls.p, ag.q_p), (st.actor_rls.p, ag.a_p)):
        got = np.asarray(got, np.float64)
        assert np.max(np.abs(got - want)) <= rtol * np.max(np.abs(want)), name
    assert float(st.sigma) == pytest.approx(ag.sigma, rel=1e-6)
    assert int(st.trial_t) == ag.trial_t and np.array_equal(np.asarray(st.lengths), ag.lengths)
    assert np.max(np.abs(ag.q_vec)) > 0.1  # it learned something to compare


@pytest.mark.parametrize("actor_obs_scale", [(), (0.1, 1.0, 1.0, 1.0)],
                         ids=["obs-scale", "own-actor-scale"])
def test_act_matches_imqelm_act(actor_obs_scale):
    cfg = I.IMQELMConfig(force_levels=(-1.0, -0.5, 0.0, 0.5, 1.0),
                         actor_obs_scale=actor_obs_scale)
    st = I.init(jax.random.PRNGKey(1), cfg)
    ag = N.Agent(cfg, _hidden(st))
    rng = np.random.default_rng(2)
    obs = rng.uniform(-1, 1, (200, 4)) * np.asarray(cfg.obs_scale)
    us = rng.uniform(0, 1, 200)
    jax_idx, _ = jax.vmap(lambda o, u: I.act(st, o, u, cfg))(jnp.asarray(obs, jnp.float32),
                                                             jnp.asarray(us, jnp.float32))
    ours = np.array([ag.act(o, u) for o, u in zip(obs, us, strict=True)])
    assert np.mean(ours == np.asarray(jax_idx)) >= 0.99  # a float32 tie may round apart
    assert len(set(ours)) >= 3
    greedy = jax.vmap(lambda o: I.act_greedy(st, o, cfg))(jnp.asarray(obs, jnp.float32))
    assert np.mean(np.array([ag.act_greedy(o) for o in obs]) == np.asarray(greedy)) >= 0.99


def test_commit_after_acts_without_noise_as_imqelm_does():
    cfg = I.IMQELMConfig(commit_after=3)
    st = I.init(jax.random.PRNGKey(1), cfg)
    ag = N.Agent(cfg, _hidden(st))
    obs = np.asarray([0.01, -0.1, 0.0, 0.05])
    for t, u in ((0, 0.999), (2, 0.001), (3, 0.999), (50, 0.001)):
        ag.trial_t = t
        ours = ag.act(obs, u)
        theirs, _ = I.act(st._replace(trial_t=jnp.asarray(t)), jnp.asarray(obs, jnp.float32),
                          jnp.asarray(u, jnp.float32), cfg)
        assert ours == int(theirs)
        assert (ag.levels[ours] == ag.act_greedy(obs)) == (t >= 3)


def test_mean_level_matches():
    cfg = I.IMQELMConfig(force_levels=(-1.0, 0.0, 1.0, 0.5, -0.5))
    ag = N.Agent(cfg, N.draw(np.random.default_rng(0), cfg))
    for sigma in (0.05, 0.5, 2.0):
        ag.sigma = sigma
        for u in (-1.7, -0.3, 0.0, 0.21, 1.2):
            want = float(I.mean_level(jnp.float32(u), jnp.float32(sigma), cfg))
            assert ag.mean_level(u) == pytest.approx(want, abs=1e-5)


def test_a_stuck_run_redraws_both_elms():
    # the rule's knobs pinned: the lengths below are chosen for them, not for the preset's
    cfg = I.IMQELMConfig(stuck_history=3, stuck_diff=100)
    ag = N.Agent(cfg, N.draw(np.random.default_rng(0), cfg), np.random.default_rng(1))
    ag.observe(np.zeros(4), 0, -1.0, np.full(4, 0.01), False)
    before = ag.w_q.copy()
    for length in (400, 90):  # [0, 0, 400], then [0, 400, 90]: lengths far apart
        ag.trial_t = length
        ag.on_failure()
    assert ag.redraws == 0 and np.array_equal(ag.w_q, before)
    ag.trial_t = 120  # [400, 90, 120]: still 310 apart
    ag.on_failure()
    assert ag.redraws == 0
    ag.trial_t = 150  # [90, 120, 150]: all within stuck_diff = 100
    ag.on_failure()
    assert ag.redraws == 1 and not np.array_equal(ag.w_q, before)
    assert np.array_equal(ag.lengths, np.zeros(cfg.stuck_history))
    assert np.array_equal(ag.q_vec, np.zeros(2 * ag.k))
    assert np.array_equal(ag.q_p, np.eye(2 * ag.k) / cfg.ridge)
    assert ag.sigma == pytest.approx(cfg.actor_noise * cfg.noise_decay**4)
    # the JAX rule on the same lengths agrees
    st = I.init(jax.random.PRNGKey(0), cfg)._replace(lengths=jnp.asarray([0, 90, 120]),
                                                     trial_t=jnp.asarray(150))
    new = I.on_failure(st, jnp.asarray(True), cfg)
    assert not np.array_equal(np.asarray(new.q.w), np.asarray(st.q.w))


def test_keep_after_restores_the_kept_elms_once_as_imqelm_does():
    cfg = I.IMQELMConfig(stuck_history=2, stuck_diff=10, keep_after=2)
    ag = N.Agent(cfg, N.draw(np.random.default_rng(0), cfg), np.random.default_rng(1))
    for _ in range(4):
        ag.observe(np.full(4, 0.01), 3, -1.0, np.full(4, 0.02), False)
        if ag.trial_t == 2:
            want = (ag.w_q.copy(), ag.a_beta.copy(), ag.q_p.copy())
    assert not np.array_equal(ag.a_beta, want[1])
    for length in (50, 55):  # [0, 50], then [50, 55]: a stall
        ag.trial_t = length
        ag.on_failure()
    assert ag.redraws == 1 and ag.kept is None
    for a, b in zip((ag.w_q, ag.a_beta, ag.q_p), want, strict=True):
        np.testing.assert_array_equal(a, b)
    for length in (50, 55):  # the next stall draws anew
        ag.trial_t = length
        ag.on_failure()
    assert ag.redraws == 2 and not np.array_equal(ag.w_q, want[0])


def test_a_short_protocol_run_is_a_function_of_its_seed():
    a = N.run(1500, seed=5)
    b = N.run(1500, seed=5)
    c = N.run(1500, seed=6)
    assert a["steps"] == 1500 and a["failures"] > 0 and not a["done"]
    assert a["trial_lengths"].sum() <= 1500 and len(a["trial_lengths"]) == a["failures"]
    for key in ("failures", "redraws", "nonfinite"):
        assert a[key] == b[key]
    for key in ("trial_lengths", "q_beta", "actor_beta"):
        assert np.array_equal(a[key], b[key])
    assert not np.array_equal(a["q_beta"], c["q_beta"])
    assert np.all(np.isfinite(a["q_beta"])) and a["wall_s"] > 0


def test_protocol_limits_and_the_no_learning_control():
    proto = ProtocolConfig(max_failures=3)
    # the action ELM on obs_scale: it does not learn to balance in 4 trials (the preset's
    # own actor_obs_scale mostly does, and would end the run by success instead)
    r = N.run(100_000, seed=0, cfg=I.IMQELMConfig(actor_obs_scale=()), protocol=proto)
    assert r["done"] and not r["success"] and r["failures"] == 4
    # learn=False: the action ELM keeps its drawn weights (as random-search)
    cfg = I.IMQELMConfig(learn=False, reinit_when_stuck=False)
    r = N.run(300, seed=1, cfg=cfg, record=True)
    assert np.array_equal(r["q_beta"], np.zeros_like(r["q_beta"]))
    first = N.draw(np.random.default_rng(1), cfg).beta_a
    assert np.array_equal(r["actor_beta"], first)
    assert r["obs"].shape == (300, 4) and r["action"].shape == (300,)


def test_module_imports_no_jax():
    code = ("import sys, benchmarks.numpy_imqelm; "
            "sys.exit(any(m == 'jax' or m.startswith(('jax.', 'jaxlib')) for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_actor_obs_scale_is_the_action_elms_input():
    """With ``actor_obs_scale`` the NumPy action ELM sees ``obs / actor_obs_scale``, as
    ``imqelm.actor_output`` does, and the evaluation ELM still ``obs / obs_scale``."""
    wide = (0.1, 1.0, 1.0, 1.0)
    cfg = I.IMQELMConfig(actor_obs_scale=wide)
    st = I.init(jax.random.PRNGKey(5), cfg)
    ag = N.Agent(cfg, _hidden(st))
    same = N.Agent(I.IMQELMConfig(actor_obs_scale=()), _hidden(st))
    assert np.array_equal(ag.actor_scale, wide)
    assert np.array_equal(ag.scale, cfg.obs_scale)
    obs = np.random.default_rng(4).uniform(-1, 1, (64, 4)) * np.asarray(wide)
    u_np = np.array([ag.actor_features(o) @ ag.a_beta for o in obs])
    u_jax = np.asarray(jax.vmap(lambda o: I.actor_output(st.actor, o, cfg))(
        jnp.asarray(obs, jnp.float32)))
    np.testing.assert_allclose(u_np, u_jax, rtol=1e-4, atol=1e-5)
    u_old = np.array([same.actor_features(o) @ same.a_beta for o in obs])
    assert np.max(np.abs(u_old - u_np)) > 0.1  # the scale matters on these states
    np.testing.assert_array_equal(ag.q_features(obs[0], 0.5), same.q_features(obs[0], 0.5))


def test_a_stall_redraws_both_elms_as_imqelm(transitions):
    """After a stall the NumPy learner re-draws both ELMs, as ``imqelm.redraw`` does (the
    new draws come from another generator, so only the change is compared)."""
    cfg = I.IMQELMConfig(stuck_history=2, stuck_diff=10)
    st = I.init(jax.random.PRNGKey(3), cfg)
    ag = N.Agent(cfg, _hidden(st))
    yes = jnp.asarray(True)
    for obs, a, r, nxt, _ in transitions(cfg, 6):
        st = I.observe(st, jnp.asarray(obs, jnp.float32), jnp.asarray(a),
                       jnp.asarray(r, jnp.float32), jnp.asarray(nxt, jnp.float32),
                       jnp.asarray(False), yes, cfg)[0]
        ag.observe(obs, a, r, nxt, False)
    before = {"critic": np.copy(ag.q_p), "actor": np.copy(ag.a_p)}
    jax_before = {"critic": np.asarray(st.q_rls.p), "actor": np.asarray(st.actor_rls.p)}
    st = I.on_failure(st, yes, cfg)  # 6 steps after a history of zeros: a stall
    ag.on_failure()
    assert ag.redraws == 1
    jax_after = {"critic": np.asarray(st.q_rls.p), "actor": np.asarray(st.actor_rls.p)}
    after = {"critic": ag.q_p, "actor": ag.a_p}
    for half in ("critic", "actor"):
        assert not np.array_equal(after[half], before[half]), half
        assert not np.array_equal(jax_after[half], jax_before[half]), half
