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
    """Transitions with their hidden features cached: the hidden layers are fixed, so a
    solve needs only matrix products over these (features are recomputed only after a
    redraw). Written a block of ``solve_every`` transitions at a time."""

    obs: chex.Array  # (N, 4) raw observations
    next_obs: chex.Array  # (N, 4)
    action: chex.Array  # (N,) int32 index into force_levels
    r_ex: chex.Array  # (N,) external reward (§4.1)
    terminal: chex.Array  # (N,) bool: the transition ended in a fall
    valid: chex.Array  # (N,) float 0/1: slot holds a transition of a live run
    h_s: chex.Array  # (N, A, k) evaluation features at (s, a) for every a
    h_next: chex.Array  # (N, A, k) evaluation features at (s', a) for every a
    h_actor: chex.Array  # (N, k) action-ELM features at s
    ptr: chex.Array  # () int32 next slot (a multiple of the block size)


class Transition(NamedTuple):
    """One step's record, as :func:`observe` returns it and :func:`store` writes it."""

    obs: chex.Array
    next_obs: chex.Array
    action: chex.Array
    r_ex: chex.Array
    terminal: chex.Array
    valid: chex.Array
    h_s: chex.Array
    h_next: chex.Array
    h_actor: chex.Array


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
    n, na = cfg.replay_size, cfg.n_actions
    f32 = jnp.float32
    return AgentState(
        q=elm.init(kq, OBS_SIZE + 1, cfg.n_hidden, 2, cfg.weight_range, cfg.bias_range),
        actor=elm.init(ka, OBS_SIZE, cfg.n_hidden, 1, cfg.weight_range, cfg.bias_range),
        q_rls=elm.rls_init(k, 1, cfg.ridge),
        actor_rls=elm.rls_init(k, 1, cfg.ridge),
        replay=Replay(
            obs=jnp.zeros((n, OBS_SIZE), f32),
            next_obs=jnp.zeros((n, OBS_SIZE), f32),
            action=jnp.zeros((n,), jnp.int32),
            r_ex=jnp.zeros((n,), f32),
            terminal=jnp.zeros((n,), bool),
            valid=jnp.zeros((n,), f32),
            h_s=jnp.zeros((n, na, k), f32),
            h_next=jnp.zeros((n, na, k), f32),
            h_actor=jnp.zeros((n, k), f32),
            ptr=jnp.zeros((), jnp.int32),
        ),
        temperature=jnp.asarray(cfg.temperature, f32),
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


def q_features_all(q: elm.ELM, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """Evaluation features at (s, a) for every a in A, shape ``(n_actions, k)``."""
    return jax.vmap(lambda lv: q_features(q, obs, lv, cfg))(_levels(cfg))


def q_values(q: elm.ELM, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """Step 2: Q(s, a) for every a in A, shape ``(n_actions,)``."""
    return jnp.sum(q_features_all(q, obs, cfg) * q.beta[None, :, 0], axis=1)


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
) -> tuple[AgentState, StepInfo, Transition]:
    """Steps 4 to 6 for one transition: V(t), H (eq. 1), R (eq. 6), the TD error (eq. 4);
    for the online solver one RLS step toward the eq. 7 target. Returns the transition
    record for :func:`store`. ``active = False`` leaves the state unchanged."""
    levels = _levels(cfg)
    h_s = q_features_all(state.q, obs, cfg)
    h_next = q_features_all(state.q, next_obs, cfg)
    beta_q = state.q.beta[None, :, 0]
    q_s = jnp.sum(h_s * beta_q, axis=1)
    q_next = jnp.sum(h_next * beta_q, axis=1)
    v_prev = jnp.max(q_s)  # V(t-1): evaluation of s_t
    # V(t): evaluation of s_{t+1}; a fall's is the fallen robot's (motivation.fallen_value)
    v_next = jnp.where(terminal, motivation.fallen_value(cfg.gamma), jnp.max(q_next))
    h, big_r = _reward(v_next, r_ex, cfg)
    a_hat = levels[jnp.argmax(q_s)]
    h_actor = elm.features(state.actor, _scale(obs, cfg), cfg.activation)
    u_actor = jnp.clip(jnp.sum(h_actor * state.actor.beta[:, 0]), -1.0, 1.0)
    info = StepInfo(
        v=v_next,
        h=h,
        big_r=big_r,
        td=motivation.td_error(r_ex, v_next, v_prev, cfg.gamma),
        r_in=motivation.internal_error(u_actor, a_hat),
    )
    record = Transition(obs=obs, next_obs=next_obs, action=action, r_ex=r_ex,
                        terminal=terminal, valid=active.astype(jnp.float32), h_s=h_s,
                        h_next=h_next, h_actor=h_actor)

    if cfg.solver == "online":
        y = motivation.q_target(q_s[action], big_r, jnp.max(q_next), terminal, cfg.gamma,
                                cfg.kappa)
        q_rls = elm.rls_update_one(state.q_rls, h_s[action], y[None], cfg.forgetting)
        a_rls = elm.rls_update_one(state.actor_rls, h_actor, a_hat[None], cfg.forgetting)
        new = state._replace(
            q=state.q._replace(beta=state.q.beta.at[:, 0].set(q_rls.beta[:, 0])),
            actor=state.actor._replace(beta=a_rls.beta),
            q_rls=q_rls,
            actor_rls=a_rls,
        )
        ok = jnp.all(jnp.isfinite(q_rls.beta)) & jnp.all(jnp.isfinite(a_rls.beta))
        state = _select_learned(active & ok, new, state)
    return state, info, record


def store(state: AgentState, block: Transition, cfg: AgentConfig) -> AgentState:
    """Writes a block of transitions (leading axis = steps) into the ring buffer at once.

    The buffer size is a multiple of the block size (``validate`` checks), so a block never
    wraps; one contiguous write per block instead of a scatter per step."""
    rep = state.replay
    m = block.obs.shape[0]
    at = rep.ptr

    def put(buf, val):
        return jax.lax.dynamic_update_slice_in_dim(buf, val.astype(buf.dtype), at, axis=0)

    replay = Replay(
        obs=put(rep.obs, block.obs), next_obs=put(rep.next_obs, block.next_obs),
        action=put(rep.action, block.action), r_ex=put(rep.r_ex, block.r_ex),
        terminal=put(rep.terminal, block.terminal), valid=put(rep.valid, block.valid),
        h_s=put(rep.h_s, block.h_s), h_next=put(rep.h_next, block.h_next),
        h_actor=put(rep.h_actor, block.h_actor),
        ptr=(at + m) % cfg.replay_size,
    )
    return state._replace(replay=replay)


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


def _refresh_features(q: elm.ELM, actor: elm.ELM, rep: Replay, cfg: AgentConfig) -> Replay:
    """Recomputes the cached features after the hidden layers were re-drawn."""
    return rep._replace(
        h_s=jax.vmap(lambda o: q_features_all(q, o, cfg))(rep.obs),
        h_next=jax.vmap(lambda o: q_features_all(q, o, cfg))(rep.next_obs),
        h_actor=jax.vmap(lambda o: elm.features(actor, _scale(o, cfg), cfg.activation))(rep.obs),
    )


def solve(state: AgentState, key: chex.PRNGKey, active: chex.Array, cfg: AgentConfig):
    """The closed-form solve of both ELMs over the replay buffer (batch solvers); for the
    online solver only a pending redraw is carried out.

    ``fqi``: ``solver_iters`` sweeps of eq. 7 (each target
    ``Q + kappa (R + gamma max Q' - Q)`` over the buffer, then a ridge solve, eq. of
    :func:`elm.solve`). ``lstdq``: the LSTD-Q fixed point of eq. 5 for the greedy policy,
    ``beta* = (sum h (h - gamma h'_greedy)^T + ridge I)^-1 sum h R``, approached with step
    kappa. Then the second output F and the action ELM are ridge-fitted to the greedy force
    of eq. 8 at the buffer's states."""
    q, actor = state.q, state.actor
    rep = state.replay
    if cfg.redraw_on_failure:
        # a fall asked for a new random hidden layer (the "weights and thresholds re-drawn"
        # reading of §4.1): the replay keeps what was learned, the solve below refits it
        kq, ka = jax.random.split(key)
        redraw = state.pending_redraw & active
        q_new = elm.redraw_hidden(kq, q, cfg.weight_range, cfg.bias_range)
        a_new = elm.redraw_hidden(ka, actor, cfg.weight_range, cfg.bias_range)
        q = jax.tree.map(lambda a, b: jnp.where(redraw, a, b), q_new, q)
        actor = jax.tree.map(lambda a, b: jnp.where(redraw, a, b), a_new, actor)
        fresh = _refresh_features(q, actor, rep, cfg)
        rep = jax.tree.map(lambda a, b: jnp.where(redraw, a, b), fresh, rep)
        if cfg.solver == "online":
            k = cfg.n_hidden + 1
            q_rls = jax.tree.map(lambda a, b: jnp.where(redraw, a, b),
                                 elm.rls_init(k, 1, cfg.ridge), state.q_rls)
            a_rls = jax.tree.map(lambda a, b: jnp.where(redraw, a, b),
                                 elm.rls_init(k, 1, cfg.ridge), state.actor_rls)
            state = state._replace(q_rls=q_rls, actor_rls=a_rls)
    if cfg.solver == "online":
        new = state._replace(q=q, actor=actor, replay=rep, pending_redraw=jnp.zeros((), bool))
        return _select_learned(active, new, state)._replace(replay=rep)

    levels = _levels(cfg)
    w = rep.valid
    n_idx = jnp.arange(cfg.replay_size)
    h_sa = rep.h_s[n_idx, rep.action]  # (N, k)
    not_term = 1.0 - rep.terminal.astype(jnp.float32)
    fall = cfg.gamma * motivation.fallen_value(cfg.gamma) * rep.terminal

    def sweep(beta0, _):
        q_sa = h_sa @ beta0
        q_next = jnp.einsum("nak,k->na", rep.h_next, beta0)
        v_next = jnp.where(rep.terminal, motivation.fallen_value(cfg.gamma),
                           jnp.max(q_next, axis=1))
        _, big_r = _reward(v_next, rep.r_ex, cfg)
        if cfg.solver == "fqi":
            y = motivation.q_target(q_sa, big_r, jnp.max(q_next, axis=1), rep.terminal,
                                    cfg.gamma, cfg.kappa)
            beta = elm.solve(h_sa, y[:, None], cfg.ridge, w)[:, 0]
        else:  # lstdq
            h_greedy = rep.h_next[n_idx, jnp.argmax(q_next, axis=1)] * not_term[:, None]
            hw = h_sa * w[:, None]
            a_mat = hw.T @ (h_sa - cfg.gamma * h_greedy) + cfg.ridge * jnp.eye(h_sa.shape[1])
            beta_star = jnp.linalg.solve(a_mat, hw.T @ (big_r + fall))
            beta = beta0 + cfg.kappa * (beta_star - beta0)
        return beta, None

    beta0 = q.beta[:, 0]
    beta, _ = jax.lax.scan(sweep, beta0, None, length=cfg.solver_iters)
    ok = jnp.all(jnp.isfinite(beta))
    beta = jnp.where(ok, beta, beta0)

    # second output F and the action ELM: regressions on the greedy force of eq. 8
    a_hat = levels[jnp.argmax(jnp.einsum("nak,k->na", rep.h_s, beta), axis=1)]
    f_beta = elm.solve(h_sa, (a_hat - levels[rep.action])[:, None], cfg.ridge, w)[:, 0]
    a_beta = elm.solve(rep.h_actor, a_hat[:, None], cfg.ridge, w)
    f_ok = jnp.all(jnp.isfinite(f_beta)) & jnp.all(jnp.isfinite(a_beta))
    q = q._replace(beta=jnp.stack([beta, jnp.where(f_ok, f_beta, q.beta[:, 1])], axis=1))
    actor = actor._replace(beta=jnp.where(f_ok, a_beta, actor.beta))

    new = state._replace(q=q, actor=actor, pending_redraw=jnp.zeros((), bool))
    return _select_learned(active, new, state)._replace(replay=rep)
