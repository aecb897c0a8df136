"""IM-Q-ELM for one unbatched run: the eight-tuple {S, A, f, H, R, Q, V, p} of §3.1 and
steps 2 to 7 of §3.3.

* S: the scaled observation ``[theta, theta_dot, x, x_dot] / obs_scale``.
* A: the forces ``force_levels * max_force`` (a discrete set; the paper gives none).
* f: the environment's ``step`` (not here).
* Q(s, a) and V(t): the evaluation ELM Net(5, n, 2) takes the state and the force and
  outputs ``[Q(s, a), F(s, a)]``; ``V(t) = max_a Q(s_{t+1}, a)`` is its evaluation of the
  state reached (eqs. 2, 9), ``F`` the driving-force change that would make the applied
  force greedy.
* H and R: eq. 1 on V(t), eq. 6 ``R = xi H + eta r_ex`` with r_ex the §4.1 reward.
* p(s, a): Boltzmann probabilities over Q(s, .) with a temperature (step 3).
* The action ELM Net(4, n, 1) learns the greedy force of eq. 8 as a function of the state;
  ``r_in = u_actor(s) - a_hat(s)`` (§3.1) is its error. It is the exported controller.

How the output weights follow eq. 7 is ``AgentConfig.solver`` (the paper does not say):
``online`` (one RLS step toward the eq. 7 target per transition), ``fqi`` (fitted Q
iteration: the eq. 7 targets over a replay buffer, ridge-solved every ``solve_every``
steps), ``lstdq`` (the fixed point of the projected eq. 5 backup, LSTD-Q).
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from imqelm_jax import elm, motivation
from imqelm_jax.config import AgentConfig

OBS_SIZE = 4


class Replay(NamedTuple):
    obs: chex.Array  # (N, 4) raw observations
    action: chex.Array  # (N,) int32 index into force_levels
    r_ex: chex.Array  # (N,) external reward (§4.1)
    next_obs: chex.Array  # (N, 4)
    terminal: chex.Array  # (N,) bool: the transition ended in a fall
    count: chex.Array  # () int32 valid entries
    ptr: chex.Array  # () int32 next slot


class AgentState(NamedTuple):
    q: elm.ELM  # evaluation ELM Net(5, n, 2)
    actor: elm.ELM  # action ELM Net(4, n, 1)
    q_rls: elm.RLSState  # online solver's state for Q (column 0 of q.beta)
    actor_rls: elm.RLSState
    replay: Replay
    temperature: chex.Array
    pending_redraw: chex.Array  # bool: a fall asked for a new hidden layer


class StepInfo(NamedTuple):
    """Diagnostics of one transition (the paper's Figures 6 to 9)."""

    v: chex.Array  # V(t): evaluation of the state reached
    h: chex.Array  # H(t), eq. 1
    big_r: chex.Array  # R, eq. 6
    td: chex.Array  # phi, eq. 4
    r_in: chex.Array  # internal error, §3.1


def init(key: chex.PRNGKey, cfg: AgentConfig) -> AgentState:
    kq, ka = jax.random.split(key)
    k = cfg.n_hidden + 1
    n = cfg.replay_size
    return AgentState(
        q=elm.init(kq, OBS_SIZE + 1, cfg.n_hidden, 2, cfg.weight_range, cfg.bias_range),
        actor=elm.init(ka, OBS_SIZE, cfg.n_hidden, 1, cfg.weight_range, cfg.bias_range),
        q_rls=elm.rls_init(k, 1, cfg.ridge),
        actor_rls=elm.rls_init(k, 1, cfg.ridge),
        replay=Replay(
            obs=jnp.zeros((n, OBS_SIZE), jnp.float32),
            action=jnp.zeros((n,), jnp.int32),
            r_ex=jnp.zeros((n,), jnp.float32),
            next_obs=jnp.zeros((n, OBS_SIZE), jnp.float32),
            terminal=jnp.zeros((n,), bool),
            count=jnp.zeros((), jnp.int32),
            ptr=jnp.zeros((), jnp.int32),
        ),
        temperature=jnp.asarray(cfg.temperature, jnp.float32),
        pending_redraw=jnp.zeros((), bool),
    )


# ------------------------------------------------------------------ evaluation and policy


def _scale(obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    return obs / jnp.asarray(cfg.obs_scale, jnp.float32)


def _levels(cfg: AgentConfig) -> chex.Array:
    return jnp.asarray(cfg.force_levels, jnp.float32)


def q_features(q: elm.ELM, obs: chex.Array, level: chex.Array, cfg: AgentConfig) -> chex.Array:
    """Hidden features of the evaluation ELM at (s, a); the force enters as its level in
    [-1, 1] so that it is on the same scale as the scaled state."""
    x = jnp.concatenate([_scale(obs, cfg), level[None]])
    return elm.features(q, x, cfg.activation)


def q_values(q: elm.ELM, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """Step 2: Q(s, a) for every a in A, shape ``(n_actions,)``."""
    h = jax.vmap(lambda lv: q_features(q, obs, lv, cfg))(_levels(cfg))  # (A, k)
    return jnp.sum(h * q.beta[None, :, 0], axis=1)


def greedy_level(q: elm.ELM, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """Eq. 8: the greedy force level ``argmax_a Q(s, a)``."""
    return _levels(cfg)[jnp.argmax(q_values(q, obs, cfg))]


def actor_level(actor: elm.ELM, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """The action ELM's output, a force level clipped to [-1, 1]."""
    return jnp.clip(elm.predict(actor, _scale(obs, cfg), cfg.activation)[0], -1.0, 1.0)


def probabilities(qs: chex.Array, temperature: chex.Array) -> chex.Array:
    """p(s, a): Boltzmann over Q(s, .) (the paper names p but not its form)."""
    return jax.nn.softmax(qs / temperature)


def act(state: AgentState, obs: chex.Array, u: chex.Array, cfg: AgentConfig):
    """Step 3: draws an action index from p(s, .) with the uniform number ``u``.

    Returns ``(action_index, force_level)``; the caller scales the level to newtons."""
    p = probabilities(q_values(state.q, obs, cfg), state.temperature)
    idx = jnp.minimum(jnp.sum(jnp.cumsum(p) < u), cfg.n_actions - 1).astype(jnp.int32)
    return idx, _levels(cfg)[idx]


def act_greedy(state: AgentState, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """The trained controller: the greedy force level of eq. 8."""
    return greedy_level(state.q, obs, cfg)


# ------------------------------------------------------------------ learning


def _reward(v_next, r_ex, cfg: AgentConfig):
    h = motivation.orientation(v_next, cfg.lam)
    return h, motivation.reward(h, r_ex, cfg.effective_xi, cfg.eta)


def observe(
    state: AgentState,
    obs: chex.Array,
    action: chex.Array,
    r_ex: chex.Array,
    next_obs: chex.Array,
    terminal: chex.Array,
    active: chex.Array,
    cfg: AgentConfig,
) -> tuple[AgentState, StepInfo]:
    """Steps 4 to 6 for one transition: H (eq. 1), R (eq. 6), the eq. 7 target; stores the
    transition and, for the online solver, takes one RLS step. ``active = False`` leaves
    the state unchanged (a finished run in a batch)."""
    levels = _levels(cfg)
    q_s = q_values(state.q, obs, cfg)
    q_next = q_values(state.q, next_obs, cfg)
    v_prev = jnp.max(q_s)  # V(t-1): evaluation of s_t
    v_next = jnp.where(terminal, 0.0, jnp.max(q_next))  # V(t): evaluation of s_{t+1}
    h, big_r = _reward(v_next, r_ex, cfg)
    a_hat = levels[jnp.argmax(q_s)]
    info = StepInfo(
        v=v_next,
        h=h,
        big_r=big_r,
        td=motivation.td_error(r_ex, v_next, v_prev, cfg.gamma),
        r_in=motivation.internal_error(actor_level(state.actor, obs, cfg), a_hat),
    )

    rep = state.replay
    n = cfg.replay_size
    ptr = rep.ptr

    def put(buf, value):
        return buf.at[ptr].set(jnp.where(active, value, buf[ptr]))

    replay = Replay(
        obs=put(rep.obs, obs),
        action=put(rep.action, action),
        r_ex=put(rep.r_ex, r_ex),
        next_obs=put(rep.next_obs, next_obs),
        terminal=put(rep.terminal, terminal),
        count=jnp.where(active, jnp.minimum(rep.count + 1, n), rep.count),
        ptr=jnp.where(active, (ptr + 1) % n, ptr),
    )
    state = state._replace(replay=replay)

    if cfg.solver == "online":
        y = motivation.q_target(q_s[action], big_r, jnp.max(q_next), terminal, cfg.gamma,
                                cfg.kappa)
        h_sa = q_features(state.q, obs, levels[action], cfg)
        q_rls = elm.rls_update_one(state.q_rls, h_sa, y[None], cfg.forgetting)
        h_s = elm.features(state.actor, _scale(obs, cfg), cfg.activation)
        a_rls = elm.rls_update_one(state.actor_rls, h_s, a_hat[None], cfg.forgetting)
        q_beta = state.q.beta.at[:, 0].set(q_rls.beta[:, 0])
        new = state._replace(
            q=state.q._replace(beta=q_beta),
            actor=state.actor._replace(beta=a_rls.beta),
            q_rls=q_rls,
            actor_rls=a_rls,
        )
        ok = jnp.all(jnp.isfinite(q_rls.beta)) & jnp.all(jnp.isfinite(a_rls.beta))
        state = _select_learned(active & ok, new, state)
    return state, info


def _select_learned(pred: chex.Array, new: AgentState, old: AgentState) -> AgentState:
    """``new`` where ``pred`` else ``old`` for the learned parts; the replay buffer is
    left out on purpose: its writes are already guarded, and selecting it would copy it."""
    pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)  # noqa: E731
    return new._replace(
        q=pick(new.q, old.q),
        actor=pick(new.actor, old.actor),
        q_rls=pick(new.q_rls, old.q_rls),
        actor_rls=pick(new.actor_rls, old.actor_rls),
        pending_redraw=jnp.where(pred, new.pending_redraw, old.pending_redraw),
    )


def on_failure(state: AgentState, active: chex.Array, cfg: AgentConfig) -> AgentState:
    """After a fall: anneal the temperature; ask for a new hidden layer if configured."""
    temp = jnp.maximum(state.temperature * cfg.temperature_decay, cfg.min_temperature)
    return state._replace(
        temperature=jnp.where(active, temp, state.temperature),
        pending_redraw=state.pending_redraw | (active & cfg.redraw_on_failure),
    )


def _batch_targets(q: elm.ELM, actor: elm.ELM, rep: Replay, cfg: AgentConfig):
    """Features at (s_i, a_i) and the eq. 7 targets over the replay buffer."""
    levels = _levels(cfg)
    h_sa = jax.vmap(lambda o, a: q_features(q, o, levels[a], cfg))(rep.obs, rep.action)
    q_sa = jnp.sum(h_sa * q.beta[None, :, 0], axis=1)
    q_next = jax.vmap(lambda o: q_values(q, o, cfg))(rep.next_obs)  # (N, A)
    v_next = jnp.where(rep.terminal, 0.0, jnp.max(q_next, axis=1))
    _, big_r = _reward(v_next, rep.r_ex, cfg)
    return h_sa, q_sa, q_next, big_r


def solve(state: AgentState, key: chex.PRNGKey, active: chex.Array, cfg: AgentConfig):
    """The closed-form solve of the evaluation and action ELMs over the replay buffer
    (the batch solvers); a no-op for the online solver except for a pending redraw."""
    q, actor = state.q, state.actor
    rep = state.replay
    # a fall asked for a new random hidden layer (the "weights and thresholds re-drawn"
    # reading of §4.1): the replay keeps what was learned, the solve below refits it
    kq, ka = jax.random.split(key)
    redraw = state.pending_redraw & active
    q_new = elm.redraw_hidden(kq, q, cfg.weight_range, cfg.bias_range)
    a_new = elm.redraw_hidden(ka, actor, cfg.weight_range, cfg.bias_range)
    q = jax.tree.map(lambda a, b: jnp.where(redraw, a, b), q_new, q)
    actor = jax.tree.map(lambda a, b: jnp.where(redraw, a, b), a_new, actor)

    if cfg.solver == "online":
        return state._replace(q=q, actor=actor, pending_redraw=jnp.zeros((), bool))

    mask = (jnp.arange(cfg.replay_size) < rep.count).astype(jnp.float32)
    levels = _levels(cfg)

    def sweep(beta0, _):
        qq = q._replace(beta=q.beta.at[:, 0].set(beta0))
        h_sa, q_sa, q_next, big_r = _batch_targets(qq, actor, rep, cfg)
        if cfg.solver == "fqi":
            y = motivation.q_target(q_sa, big_r, jnp.max(q_next, axis=1), rep.terminal,
                                    cfg.gamma, cfg.kappa)
            beta = elm.solve(h_sa, y[:, None], cfg.ridge, mask)[:, 0]
        else:  # lstdq: A beta = b with A = sum h (h - gamma h')^T, b = sum h R
            greedy = jnp.argmax(q_next, axis=1)
            h_next = jax.vmap(lambda o, a: q_features(qq, o, levels[a], cfg))(
                rep.next_obs, greedy)
            h_next = h_next * (1.0 - rep.terminal.astype(jnp.float32))[:, None]
            hw = h_sa * mask[:, None]
            a_mat = hw.T @ (h_sa - cfg.gamma * h_next) + cfg.ridge * jnp.eye(h_sa.shape[1])
            beta_star = jnp.linalg.solve(a_mat, hw.T @ big_r)
            beta = beta0 + cfg.kappa * (beta_star - beta0)
        return beta, None

    beta0 = q.beta[:, 0]
    beta, _ = jax.lax.scan(sweep, beta0, None, length=cfg.solver_iters)
    ok = jnp.all(jnp.isfinite(beta))
    beta = jnp.where(ok, beta, beta0)
    q = q._replace(beta=q.beta.at[:, 0].set(beta))

    # second output F and the action ELM: regressions on the greedy force of eq. 8
    q_s = jax.vmap(lambda o: q_values(q, o, cfg))(rep.obs)
    a_hat = levels[jnp.argmax(q_s, axis=1)]
    h_sa = jax.vmap(lambda o, a: q_features(q, o, levels[a], cfg))(rep.obs, rep.action)
    f_beta = elm.solve(h_sa, (a_hat - levels[rep.action])[:, None], cfg.ridge, mask)[:, 0]
    h_s = jax.vmap(lambda o: elm.features(actor, _scale(o, cfg), cfg.activation))(rep.obs)
    a_beta = elm.solve(h_s, a_hat[:, None], cfg.ridge, mask)
    f_ok = jnp.all(jnp.isfinite(f_beta)) & jnp.all(jnp.isfinite(a_beta))
    q = q._replace(beta=q.beta.at[:, 1].set(jnp.where(f_ok, f_beta, q.beta[:, 1])))
    actor = actor._replace(beta=jnp.where(f_ok, a_beta, actor.beta))

    new = state._replace(q=q, actor=actor, pending_redraw=jnp.zeros((), bool))
    return _select_learned(active, new, state)
