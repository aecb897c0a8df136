from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from imqelm_jax import agent as A
from imqelm_jax import config as C
from imqelm_jax import elm


def _filled(cfg, n_blocks=6, seed=0):
    """An agent whose buffer holds n_blocks blocks of random transitions."""
    st = A.init(jax.random.PRNGKey(seed), cfg)
    rng = np.random.default_rng(seed)
    m = cfg.solve_every
    for b in range(n_blocks):
        recs = []
        for i in range(m):
            obs = jnp.asarray(rng.normal(size=4) * 0.05, jnp.float32)
            nxt = obs + jnp.asarray(rng.normal(size=4) * 0.01, jnp.float32)
            a = jnp.int32(rng.integers(cfg.n_actions))
            term = jnp.asarray(i == m - 1)
            r_ex = jnp.where(jnp.abs(nxt[0]) < 0.025, 0.0, -1.0)
            _, _, rec = A.observe(st, obs, a, r_ex, nxt, term, jnp.asarray(b != 2), cfg)
            recs.append(rec)
        block = jax.tree.map(lambda *x: jnp.stack(x), *recs)
        st = A.store(st, block, cfg)
    return st


def test_incremental_gram_matches_exact():
    cfg = replace(C.AgentConfig(), replay_size=256, solve_every=64)
    st = _filled(cfg, n_blocks=7)  # wraps the ring buffer; block 2 was inactive
    exact = A.begin_chunk(st, jnp.asarray(True), cfg).replay
    np.testing.assert_allclose(st.replay.gram_q, exact.gram_q, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(st.replay.gram_a, exact.gram_a, rtol=1e-4, atol=1e-3)


def test_fqi_solve_reaches_the_ridge_solution_of_eq7():
    cfg = replace(C.AgentConfig(), replay_size=256, solve_every=64, solver_iters=1)
    st = A.begin_chunk(_filled(cfg, n_blocks=4), jnp.asarray(True), cfg)
    new = A.solve(st, jax.random.PRNGKey(0), jnp.asarray(True), cfg)
    rep = st.replay
    idx = jnp.arange(cfg.replay_size)
    lv = jnp.asarray(cfg.force_levels)
    x = A.phi(rep.h_s[idx, rep.action], lv[rep.action], cfg)
    # beta starts at 0, so Q = 0 and the eq. 7 target is kappa * (R + gamma * fallen on falls)
    q_next = jnp.zeros(cfg.replay_size)
    from imqelm_jax import motivation as M
    v_next = jnp.where(rep.terminal, M.fallen_value(cfg.gamma), q_next)
    big_r = M.reward(M.orientation(v_next, cfg.lam), rep.r_ex, cfg.xi, cfg.eta)
    y = M.q_target(0.0, big_r, q_next, rep.terminal, cfg.gamma, cfg.kappa)
    expected = elm.solve(x, y[:, None], cfg.ridge, rep.valid)[:, 0]
    # compare fitted values, not weights: near-collinear random features leave the weights
    # ill-determined in float32 while the fit itself is well defined
    np.testing.assert_allclose(x @ A.q_vector(new.q.beta, cfg), x @ expected, rtol=1e-2,
                               atol=1e-2)


def test_inactive_solve_changes_nothing():
    cfg = replace(C.AgentConfig(), replay_size=128, solve_every=64)
    st = _filled(cfg, n_blocks=2)
    new = A.solve(st, jax.random.PRNGKey(0), jnp.asarray(False), cfg)
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(new), strict=True):
        np.testing.assert_array_equal(a, b)


def test_boltzmann_probabilities_and_greedy_action():
    cfg = C.AgentConfig()
    st = A.init(jax.random.PRNGKey(1), cfg)
    k = cfg.n_hidden + 1
    # F weights that make Q(s, +1) > Q(s, -1) everywhere: the bias row of the F column
    beta = jnp.zeros((k, 2)).at[-1, 1].set(1.0)
    st = st._replace(q=st.q._replace(beta=beta))
    obs = jnp.zeros(4)
    assert float(A.act_greedy(st, obs, cfg)) == 1.0
    p = A.probabilities(A.q_values(st.q, obs, cfg), st.temperature)
    assert p[1] > 0.99 and np.isclose(float(p.sum()), 1.0)
    idx, lv = A.act(st, obs, jnp.asarray(0.999999), cfg)
    assert int(idx) == 1 and float(lv) == 1.0


def test_intrinsic_term_changes_the_reward_only_when_on():
    cfg_on = C.AgentConfig(xi=0.5)
    cfg_off = replace(cfg_on, intrinsic=False)
    st = A.init(jax.random.PRNGKey(2), cfg_on)
    st = st._replace(q=st.q._replace(beta=st.q.beta.at[-1, 0].set(-2.0)))  # V = -2
    obs = jnp.zeros(4)
    args = (obs, jnp.int32(0), jnp.asarray(-1.0), obs, jnp.asarray(False), jnp.asarray(True))
    _, on, _ = A.observe(st, *args, cfg_on)
    _, off, _ = A.observe(st, *args, cfg_off)
    np.testing.assert_allclose(float(off.big_r), -1.0)
    np.testing.assert_allclose(float(on.big_r), -1.0 + 0.5 * np.tanh(0.5 * -2.0), rtol=1e-5)
