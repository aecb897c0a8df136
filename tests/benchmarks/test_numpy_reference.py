"""The sequential NumPy reference (benchmarks/numpy_reference.py) against the JAX code it
transcribes: the pieces exactly (float64 JAX where the JAX code allows it), and a whole
protocol trajectory fed the same random inputs as ``protocol.make_runner``."""

import dataclasses
import subprocess
import sys
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import numpy_reference as R
from envs import twip
from imqelm_jax import agent as A
from imqelm_jax import config as C
from imqelm_jax import elm, motivation
from imqelm_jax import protocol as P

PARAMS = twip.default_params()


def test_params_and_constants_match_the_jax_code():
    ours = R.Params()
    theirs = {f.name for f in dataclasses.fields(PARAMS)}
    assert {f.name for f in dataclasses.fields(ours)} == theirs
    for name in theirs:
        assert getattr(ours, name) == pytest.approx(float(getattr(PARAMS, name)), rel=1e-12), name
    for gamma in (0.0, 0.5, 0.86, 1.0):
        assert R.fallen_value(gamma) == motivation.fallen_value(gamma)


def test_module_imports_no_jax():
    code = ("import sys, benchmarks.numpy_reference; "
            "sys.exit(any(m == 'jax' or m.startswith(('jax.', 'jaxlib', 'flax')) "
            "for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_dynamics_and_env_step_match_envs_twip():
    rng = np.random.default_rng(0)
    ys = rng.uniform(-1, 1, (32, 6)) * [0.3, 2.0, 1.0, 1.0, 1.0, 2.0]
    us = rng.uniform(-0.04, 0.04, (32, 2))
    dyn = jax.jit(jax.vmap(lambda y, u: twip.dynamics(y, u, PARAMS)))(
        jnp.asarray(ys, jnp.float32), jnp.asarray(us, jnp.float32))
    ref = np.stack([R.dynamics(y, u, R.Params()) for y, u in zip(ys, us, strict=True)])
    np.testing.assert_allclose(np.asarray(dyn), ref, rtol=1e-4, atol=1e-4)

    # 200 steps of a fixed force sequence (alternating pushes): each step from the same
    # state gives the same next state, reward and fall flag
    forces = 1.5 * np.sign(np.sin(np.arange(200) / 6.0)) + 0.3
    step = jax.jit(lambda s, f: twip.step(None, s, f, PARAMS))
    s = twip.from_vector(np.array([0.02, -0.03, 0.01, 0.0, 0.01, 0.0]), 0)
    rewards = []
    for f in forces:
        y = np.asarray(twip.to_vector(s), np.float64)
        _, s, r, done, _ = step(s, jnp.float32(f))
        ny, nr, ndone, _ = R.env_step(y, float(f), R.Params())
        np.testing.assert_allclose(np.asarray(twip.to_vector(s)), ny, rtol=1e-5, atol=1e-6)
        assert (float(r), bool(done)) == (nr, ndone)
        rewards.append(nr)
    assert 0 < rewards.count(0.0) < len(rewards)  # both rewards occur

    # and a closed loop (fixed linear feedback) stays on the same trajectory for 200 steps
    gain = _lqr_gain()

    def body(s, _):
        _, s, r, done, _ = twip.step(None, s, jnp.dot(gain, twip.observe(s)), PARAMS)
        return s, twip.to_vector(s)

    y0 = np.array([0.05, -0.05, 0.05, 0.05, 0.0, 0.0])
    _, jys = jax.jit(lambda s: jax.lax.scan(body, s, None, length=200))(twip.from_vector(y0, 0))
    y, nys = y0, []
    for _ in range(200):
        y, _, done, _ = R.env_step(y, float(gain @ y[:4]), R.Params())
        nys.append(y)
        assert not done
    np.testing.assert_allclose(np.asarray(jys), np.asarray(nys), rtol=1e-4, atol=1e-5)

    # falls, leaving the floor and non-finite states end a trial the same way
    for y in ([0.25, 0, 0, 0, 0, 0], [0, 0, 2.5, 1.0, 0, 0], [0.01, 0, 0, 0, 0, 0]):
        _, _, r, done, info = twip.step(None, twip.from_vector(np.array(y), 0), 0.0, PARAMS)
        _, nr1, ndone1, nonfinite = R.env_step(np.array(y, float), 0.0, R.Params())
        assert (float(r), bool(done), bool(info["nonfinite"])) == (nr1, ndone1, nonfinite)
    _, _, ndone1, nonfinite = R.env_step(np.zeros(6), 1.0, replace(R.Params(), dt=1e200))
    assert ndone1 and nonfinite


def _lqr_gain():
    import scipy.linalg

    a, b = (np.asarray(m, np.float64) for m in twip.linear_model(PARAMS))
    sol = scipy.linalg.solve_continuous_are(a, b, np.diag([10.0, 1.0, 10.0, 1.0]), np.eye(1))
    return -(b.T @ sol)[0]


def _agent_pair(cfg, seed):
    """A JAX agent state and the NumPy agent with the same hidden layers."""
    st = A.init(jax.random.PRNGKey(seed), cfg)
    hidden = R.Hidden(*(np.asarray(x) for x in (st.q.w, st.q.b, st.actor.w, st.actor.b)))
    return st, R.Agent(cfg, hidden)


def test_act_matches_agent_act_on_the_same_uniforms():
    cfg = C.AgentConfig()
    rng = np.random.default_rng(1)
    obs = rng.uniform(-1, 1, (400, 4)) * [0.2, 1.0, 1.0, 1.0]
    us = rng.uniform(size=400)
    with jax.enable_x64(True):  # float64 on both sides: the draws must agree exactly
        st, npa = _agent_pair(cfg, 3)
        beta = rng.normal(size=st.q.beta.shape) * 0.01
        temp = 0.05
        st = st._replace(q=st.q._replace(beta=jnp.asarray(beta)),
                         temperature=jnp.asarray(temp))
        idx, _ = jax.jit(jax.vmap(lambda o, u: A.act(st, o, u, cfg)))(jnp.asarray(obs),
                                                                       jnp.asarray(us))
    npa.vec = np.concatenate([beta[:, 0], beta[:, 1]])
    npa.temperature = temp
    ref = [npa.act(o, u) for o, u in zip(obs, us, strict=True)]
    np.testing.assert_array_equal(np.asarray(idx), ref)
    assert 0.2 < np.mean(ref) < 0.8  # both actions drawn: a real test of the draw


def test_solve_matches_agent_solve_on_the_same_replay():
    cfg = replace(C.AgentConfig(), replay_size=256)
    n_valid = 200  # the rest of the JAX buffer is empty (valid = 0)
    rng = np.random.default_rng(2)
    obs = rng.uniform(-1, 1, (256, 4)) * [0.2, 1.0, 0.5, 1.0]
    next_obs = obs + rng.normal(size=(256, 4)) * 0.02
    action = rng.integers(0, cfg.n_actions, 256)
    terminal = rng.uniform(size=256) < 0.1
    r_ex = np.where(rng.uniform(size=256) < 0.5, 0.0, -1.0)
    valid = (np.arange(256) < n_valid).astype(float)
    with jax.enable_x64(True):
        st, npa = _agent_pair(cfg, 4)
        feats = jax.jit(jax.vmap(lambda o: A.q_features_all(st.q, o, cfg)))
        actor_feats = jax.jit(jax.vmap(
            lambda o: elm.features(st.actor, A._scale(o, cfg), cfg.activation)))
        h_s, h_next, h_actor = feats(obs), feats(next_obs), actor_feats(obs)
        beta0 = rng.normal(size=st.q.beta.shape) * 0.5
        rep = st.replay._replace(
            obs=jnp.asarray(obs), next_obs=jnp.asarray(next_obs), action=jnp.asarray(action),
            r_ex=jnp.asarray(r_ex), terminal=jnp.asarray(terminal), valid=jnp.asarray(valid),
            h_s=h_s, h_next=h_next, h_actor=h_actor)
        st = st._replace(q=st.q._replace(beta=jnp.asarray(beta0)), replay=rep)
        if hasattr(A, "begin_chunk"):  # the agent keeps Gram matrices of its buffer
            st = A.begin_chunk(st, jnp.asarray(True), cfg)
        out = jax.jit(lambda s: A.solve(s, jax.random.PRNGKey(0), jnp.asarray(True), cfg))(st)
        q_beta, a_beta = np.asarray(out.q.beta), np.asarray(out.actor.beta)[:, 0]

    # the NumPy agent's own features of the same states agree (to the float32 rounding of
    # obs_scale in agent._scale) ...
    for i in range(n_valid):
        npa.observe(obs[i], action[i], r_ex[i], next_obs[i], terminal[i])
    np.testing.assert_allclose(npa.h_s[:n_valid], np.asarray(h_s)[:n_valid], atol=1e-7)
    np.testing.assert_allclose(npa.h_next[:n_valid], np.asarray(h_next)[:n_valid], atol=1e-7)
    np.testing.assert_allclose(npa.h_actor[:n_valid], np.asarray(h_actor)[:n_valid],
                               atol=1e-7)
    # ... and on exactly the same buffer contents the solve gives the same weights
    npa.h_s[:n_valid] = np.asarray(h_s)[:n_valid]
    npa.h_next[:n_valid] = np.asarray(h_next)[:n_valid]
    npa.h_actor[:n_valid] = np.asarray(h_actor)[:n_valid]
    npa.vec = np.concatenate([beta0[:, 0], beta0[:, 1]])
    npa.solve()
    np.testing.assert_allclose(npa.q_beta, q_beta, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(npa.actor_beta, a_beta, rtol=1e-7, atol=1e-9)
    assert np.abs(q_beta - beta0).max() > 0.1  # the solve moved the weights


def _shared_inputs(key, cfg, n_steps):
    """What ``protocol`` draws for run ``key``: the hidden layers (``init_run``), the
    per-step uniforms of the first chunk (``_chunk``) and the reset states
    (``_reset_key``)."""
    ag = A.init(jax.random.fold_in(key, 0), cfg.agent)
    hidden = R.Hidden(*(np.asarray(x) for x in (ag.q.w, ag.q.b, ag.actor.w, ag.actor.b)))
    ck = jax.random.fold_in(jax.random.fold_in(key, 2), 0)
    m = cfg.agent.solve_every
    us = np.asarray(jax.random.uniform(jax.random.fold_in(ck, 0), (n_steps // m, m))).ravel()
    resets = jax.vmap(lambda i: twip.to_vector(twip.reset(P._reset_key(key, i), PARAMS)[1]))(
        jnp.arange(n_steps + 1))
    return hidden, us, np.asarray(resets)


# ridge 0.1 instead of the paper's 1e-3: with 1e-3 the Gram's condition number (~5e5)
# makes float32 (JAX) and float64 (NumPy) weights differ by a few percent after a few
# solves, and Boltzmann draws at T = 0.05 then part; the solve's algebra at the paper's
# ridge is checked exactly (float64 on both sides) above.
CASES = {
    # 320 steps, 5 solves, the 128-transition ring buffer wraps twice, 11 falls
    "falls": dict(seed=0, success_steps=15000),
    # four falls, one solve, then a trial that reaches success_steps ends the run
    "success": dict(seed=1, success_steps=50),
}


@pytest.mark.parametrize("case", list(CASES))
def test_trajectory_matches_the_protocol(case):
    n = 320
    seed, success_steps = CASES[case]["seed"], CASES[case]["success_steps"]
    cfg = C.preset("q-reading")
    cfg = replace(cfg, agent=replace(cfg.agent, replay_size=128, ridge=0.1),
                  protocol=replace(cfg.protocol, chunk_steps=n, trace_steps=n, max_failures=n,
                                   success_steps=success_steps))
    key = jax.random.PRNGKey(seed)
    runner = P.make_runner(cfg)
    st = runner.chunk(runner.init(key[None]), jnp.asarray(0, jnp.int32))
    st = jax.tree.map(lambda x: np.asarray(x[0]), st)
    hidden, us, resets = _shared_inputs(key, cfg, n)
    r = R.run(n, 123, cfg, hidden=hidden, uniforms=us, resets=resets, record=True)

    steps = int(st.t)
    assert r["steps"] == steps and r["failures"] == int(st.failures)
    assert r["success"] == bool(st.success) and r["done"] == bool(st.done)
    tl = st.trial_lengths[st.trial_lengths >= 0]
    np.testing.assert_array_equal(r["trial_lengths"], tl)
    assert r["failures"] >= 1 and steps >= cfg.agent.solve_every  # a fall and a solve
    if case == "success":
        assert r["success"] and steps < n and tl[-1] == success_steps
    else:
        assert steps == n and r["failures"] >= 5
    # the same actions (the trace holds the force applied), nearly the same states
    forces = PARAMS.max_force * np.asarray(cfg.agent.force_levels)[r["action"]]
    np.testing.assert_array_equal(st.train_trace[:steps, 4], forces.astype(np.float32))
    err = np.abs(st.train_trace[:steps, :4] - r["obs"]).max(axis=0)
    assert (err <= [1e-3, 1e-2, 1e-3, 1e-3]).all(), err  # theta, theta_dot, x, x_dot
    # and nearly the same evaluation: Q at the visited states
    npa = R.Agent(cfg.agent, hidden)
    feats = np.stack([npa.phi(npa.q_features_all(o), npa.levels) for o in r["obs"]])
    q_np = feats @ np.concatenate([r["q_beta"][:, 0], r["q_beta"][:, 1]])
    q_jax = feats @ np.concatenate([st.agent.q.beta[:, 0], st.agent.q.beta[:, 1]])
    assert np.abs(q_np - q_jax).max() <= 1e-3 * max(1.0, np.abs(q_np).max())
    np.testing.assert_allclose(r["actor_beta"], st.agent.actor.beta[:, 0], atol=1e-3)


def test_run_draws_its_own_inputs_and_is_reproducible():
    a, b = R.run(300, 5), R.run(300, 5)
    assert a["steps"] == 300 and a["failures"] == b["failures"] > 0
    np.testing.assert_array_equal(a["trial_lengths"], b["trial_lengths"])
    assert a["trial_lengths"].sum() <= 300 and a["wall_s"] > 0
    np.testing.assert_array_equal(a["q_beta"], b["q_beta"])
    assert R.run(300, 6)["trial_lengths"].tolist() != a["trial_lengths"].tolist()
