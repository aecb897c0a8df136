"""The discrete-action Q reading of IM-Q-ELM (``im-q-discrete`` / ``q-discrete``, preset
``q-reading``) for one unbatched run: the eight-tuple {S, A, f, H, R, Q, V, p} of §3.1 and
steps 2 to 7 of §3.3, Q-learning over a discrete force set, acting greedily on Q. It
never balances (``docs/learning.md``); the paper's learner as this project runs it is
:mod:`imqelm_jax.imqelm` (``im-q-elm``).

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
#: the plain form (``intrinsic`` false) computes what the IM form computes at xi = 0, bit
#: for bit (xi enters only eq. 6's ``xi H``), so the two can run as one program with xi
#: traced (``protocol.shared_program``; tests/imqelm_jax/test_protocol.py)
PLAIN_IS_XI_ZERO = True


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
    # Gram matrices of the valid rows, kept up to date block by block (the features are
    # fixed, so a solve needs no pass over the buffer to form them); recomputed exactly by
    # begin_chunk so that float32 round-off cannot accumulate
    gram_q: chex.Array  # (p, p) sum of phi(s, a) phi(s, a)^T
    gram_a: chex.Array  # (k, k) sum of h_actor h_actor^T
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
        q_rls=elm.rls_init(_n_qparams(cfg), 1, cfg.ridge),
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
            gram_q=jnp.zeros((_n_qparams(cfg), _n_qparams(cfg)), f32),
            gram_a=jnp.zeros((k, k), f32),
            ptr=jnp.zeros((), jnp.int32),
        ),
        temperature=jnp.asarray(
            cfg.actor_noise if cfg.behaviour == "actor" else cfg.temperature, f32),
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
    x = jnp.concatenate([_scale(obs, cfg), cfg.action_input_gain * level[None]])
    return elm.features(q, x, cfg.activation)


def _n_qparams(cfg: AgentConfig) -> int:
    k = cfg.n_hidden + 1
    return 2 * k if cfg.q_head == "value_force" else k


def phi(h: chex.Array, level: chex.Array, cfg: AgentConfig) -> chex.Array:
    """The regressors of Q at features ``h`` (..., k) for force ``level`` (...).

    ``value_force``: ``Q(s, a) = V + a F`` with the evaluation ELM's two outputs V (column
    0) and F (column 1), so the regressors are ``[h, a h]``: F is the sensitivity of the
    evaluation to the driving force, and its sign the greedy direction of eq. 8.
    ``single``: ``Q(s, a) = V`` (column 0 alone) at input (s, a)."""
    if cfg.q_head == "value_force":
        return jnp.concatenate([h, level[..., None] * h], axis=-1)
    return h


def q_vector(beta: chex.Array, cfg: AgentConfig) -> chex.Array:
    """The output weights that define Q, flattened to match :func:`phi`."""
    if cfg.q_head == "value_force":
        return jnp.concatenate([beta[:, 0], beta[:, 1]])
    return beta[:, 0]


def with_q_vector(beta: chex.Array, vec: chex.Array, cfg: AgentConfig) -> chex.Array:
    k = beta.shape[0]
    if cfg.q_head == "value_force":
        return jnp.stack([vec[:k], vec[k:]], axis=1)
    return beta.at[:, 0].set(vec)


def q_from_features(h_all: chex.Array, beta: chex.Array, cfg: AgentConfig) -> chex.Array:
    """Q(s, a) for every a from the cached features ``h_all`` (..., A, k)."""
    return _q_of(h_all, _levels(cfg), q_vector(beta, cfg), cfg)


# phi(h, a) @ vec and friends without forming phi: the solves run over the whole buffer,
# where materialising [h, a h] would double the memory traffic


def _q_of(h: chex.Array, lv: chex.Array, vec: chex.Array, cfg: AgentConfig) -> chex.Array:
    k = h.shape[-1]
    if cfg.q_head == "value_force":
        return h @ vec[:k] + lv * (h @ vec[k:])
    return h @ vec


def _xt_y(h: chex.Array, lv: chex.Array, y: chex.Array, cfg: AgentConfig) -> chex.Array:
    """sum_i phi_i y_i for rows h (N, k), levels lv (N,), weights-included y (N,)."""
    if cfg.q_head == "value_force":
        return jnp.concatenate([h.T @ y, h.T @ (lv * y)])
    return h.T @ y


def _xt_x(h1, lv1, w, h2, lv2, cfg: AgentConfig) -> chex.Array:
    """sum_i w_i phi(h1_i, lv1_i) phi(h2_i, lv2_i)^T, assembled from k x k blocks."""
    hw = h1 * w[:, None]
    if cfg.q_head == "value_force":
        a = hw.T @ h2
        b = hw.T @ (h2 * lv2[:, None])
        c = (hw * lv1[:, None]).T @ h2
        d = (hw * lv1[:, None]).T @ (h2 * lv2[:, None])
        return jnp.block([[a, b], [c, d]])
    return hw.T @ h2


def q_features_all(q: elm.ELM, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """Evaluation features at (s, a) for every a in A, shape ``(n_actions, k)``."""
    return jax.vmap(lambda lv: q_features(q, obs, lv, cfg))(_levels(cfg))


def q_values(q: elm.ELM, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """Step 2: Q(s, a) for every a in A, shape ``(n_actions,)``."""
    return q_from_features(q_features_all(q, obs, cfg), q.beta, cfg)


def greedy_level(q: elm.ELM, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """Eq. 8: the greedy force level ``argmax_a Q(s, a)``."""
    return _levels(cfg)[jnp.argmax(q_values(q, obs, cfg))]


def actor_level(actor: elm.ELM, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """The action ELM's output, a force level clipped to [-1, 1]."""
    return jnp.clip(elm.predict(actor, _scale(obs, cfg), cfg.activation)[0], -1.0, 1.0)


def probabilities(qs: chex.Array, temperature: chex.Array) -> chex.Array:
    """p(s, a): Boltzmann over Q(s, .) (the paper names p but not its form)."""
    return jax.nn.softmax(qs / temperature)


def _nearest_level(x: chex.Array, cfg: AgentConfig) -> chex.Array:
    return jnp.argmin(jnp.abs(_levels(cfg) - x)).astype(jnp.int32)


def act(state: AgentState, obs: chex.Array, u: chex.Array, cfg: AgentConfig):
    """Step 3: chooses the action with the uniform number ``u``.

    ``behaviour = "q"``: draws from p(s, .), Boltzmann over Q. ``behaviour = "actor"``: the
    action ELM's force plus Gaussian noise of std ``actor_noise`` (the inverse normal CDF of
    ``u``), rounded to the nearest level of A. Returns ``(action_index, force_level)``."""
    if cfg.behaviour == "actor":
        # state.temperature is the exploration scale: here the noise std, annealed per fall
        noise = state.temperature * jax.scipy.special.ndtri(jnp.clip(u, 1e-6, 1 - 1e-6))
        idx = _nearest_level(actor_level(state.actor, obs, cfg) + noise, cfg)
        return idx, _levels(cfg)[idx]
    p = probabilities(q_values(state.q, obs, cfg), state.temperature)
    idx = jnp.minimum(jnp.sum(jnp.cumsum(p) < u), cfg.n_actions - 1).astype(jnp.int32)
    return idx, _levels(cfg)[idx]


def act_greedy(state: AgentState, obs: chex.Array, cfg: AgentConfig) -> chex.Array:
    """The trained controller: the greedy force level of eq. 8 (``behaviour = "q"``) or
    the action ELM's force rounded to A (``behaviour = "actor"``)."""
    if cfg.behaviour == "actor":
        return _levels(cfg)[_nearest_level(actor_level(state.actor, obs, cfg), cfg)]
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
    q_s = q_from_features(h_s, state.q.beta, cfg)
    q_next = q_from_features(h_next, state.q.beta, cfg)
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
        x_sa = phi(h_s[action], levels[action], cfg)
        q_rls = elm.rls_update_one(state.q_rls, x_sa, y[None], cfg.forgetting)
        a_rls = elm.rls_update_one(state.actor_rls, h_actor, a_hat[None], cfg.forgetting)
        new = state._replace(
            q=state.q._replace(beta=with_q_vector(state.q.beta, q_rls.beta[:, 0], cfg)),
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
    keep = block.valid > 0  # steps of a finished run leave their slots as they were

    def put(buf, val):
        old = jax.lax.dynamic_slice_in_dim(buf, at, m, axis=0)
        mask = keep.reshape((m,) + (1,) * (buf.ndim - 1))
        return jax.lax.dynamic_update_slice_in_dim(
            buf, jnp.where(mask, val.astype(buf.dtype), old), at, axis=0)

    levels = _levels(cfg)
    old_a = jax.lax.dynamic_slice_in_dim(rep.action, at, m)
    old_w = jax.lax.dynamic_slice_in_dim(rep.valid, at, m)
    old_hs = jax.lax.dynamic_slice_in_dim(rep.h_s, at, m)
    old_ha = jax.lax.dynamic_slice_in_dim(rep.h_actor, at, m)
    new_w = jnp.where(keep, block.valid, old_w)
    new_a = jnp.where(keep, block.action, old_a)
    new_hs = jnp.where(keep[:, None, None], block.h_s, old_hs)
    new_ha = jnp.where(keep[:, None], block.h_actor, old_ha)
    x_old = phi(old_hs[jnp.arange(m), old_a], levels[old_a], cfg)
    x_new = phi(new_hs[jnp.arange(m), new_a], levels[new_a], cfg)
    gram_q = rep.gram_q + (x_new * new_w[:, None]).T @ x_new - (x_old * old_w[:, None]).T @ x_old
    gram_a = (rep.gram_a + (new_ha * new_w[:, None]).T @ new_ha
              - (old_ha * old_w[:, None]).T @ old_ha)
    # a block of a finished run adds and subtracts the same rows, which does not cancel in
    # float32: leave its Gram matrices untouched, so that a run's final state does not
    # depend on how many chunks the rest of its batch still needs
    any_kept = jnp.any(keep)
    gram_q = jnp.where(any_kept, gram_q, rep.gram_q)
    gram_a = jnp.where(any_kept, gram_a, rep.gram_a)

    replay = Replay(
        gram_q=gram_q, gram_a=gram_a,
        obs=put(rep.obs, block.obs), next_obs=put(rep.next_obs, block.next_obs),
        action=put(rep.action, block.action), r_ex=put(rep.r_ex, block.r_ex),
        terminal=put(rep.terminal, block.terminal), valid=put(rep.valid, block.valid),
        h_s=put(rep.h_s, block.h_s), h_next=put(rep.h_next, block.h_next),
        h_actor=put(rep.h_actor, block.h_actor),
        ptr=jnp.where(jnp.any(keep), (at + m) % cfg.replay_size, at),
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


def _exact_grams(rep: Replay, cfg: AgentConfig) -> Replay:
    h_sa = rep.h_s[jnp.arange(cfg.replay_size), rep.action]
    lv = _levels(cfg)[rep.action]
    return rep._replace(gram_q=_xt_x(h_sa, lv, rep.valid, h_sa, lv, cfg),
                        gram_a=(rep.h_actor * rep.valid[:, None]).T @ rep.h_actor)


def begin_chunk(state: AgentState, active: chex.Array, cfg: AgentConfig) -> AgentState:
    """Called by the protocol at the start of each chunk: exact Gram matrices."""
    rep = state.replay
    exact = _exact_grams(rep, cfg)
    return state._replace(replay=rep._replace(
        gram_q=jnp.where(active, exact.gram_q, rep.gram_q),
        gram_a=jnp.where(active, exact.gram_a, rep.gram_a)))


def _refresh_features(q: elm.ELM, actor: elm.ELM, rep: Replay, cfg: AgentConfig) -> Replay:
    """Recomputes the cached features after the hidden layers were re-drawn."""
    return _exact_grams(rep._replace(
        h_s=jax.vmap(lambda o: q_features_all(q, o, cfg))(rep.obs),
        h_next=jax.vmap(lambda o: q_features_all(q, o, cfg))(rep.next_obs),
        h_actor=jax.vmap(lambda o: elm.features(actor, _scale(o, cfg), cfg.activation))(rep.obs),
    ), cfg)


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
                                 elm.rls_init(_n_qparams(cfg), 1, cfg.ridge), state.q_rls)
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
    lv_sa = levels[rep.action]
    not_term = 1.0 - rep.terminal.astype(jnp.float32)
    fall = cfg.gamma * motivation.fallen_value(cfg.gamma) * rep.terminal
    gram = rep.gram_q + cfg.ridge * jnp.eye(rep.gram_q.shape[0], dtype=rep.gram_q.dtype)

    def sweep(vec0, _):
        q_sa = _q_of(h_sa, lv_sa, vec0, cfg)
        q_next = _q_of(rep.h_next, levels, vec0, cfg)  # (N, A)
        v_next = jnp.where(rep.terminal, motivation.fallen_value(cfg.gamma),
                           jnp.max(q_next, axis=1))
        _, big_r = _reward(v_next, rep.r_ex, cfg)
        if cfg.solver == "fqi":
            y = motivation.q_target(q_sa, big_r, jnp.max(q_next, axis=1), rep.terminal,
                                    cfg.gamma, cfg.kappa)
            vec = jnp.linalg.solve(gram, _xt_y(h_sa, lv_sa, w * y, cfg))
        else:  # lstdq
            g = jnp.argmax(q_next, axis=1)
            h_g = rep.h_next[n_idx, g] * not_term[:, None]
            a_mat = gram - cfg.gamma * _xt_x(h_sa, lv_sa, w, h_g, levels[g], cfg)
            vec_star = jnp.linalg.solve(a_mat, _xt_y(h_sa, lv_sa, w * (big_r + fall), cfg))
            vec = vec0 + cfg.kappa * (vec_star - vec0)
        return vec, None

    vec0 = q_vector(q.beta, cfg)
    vec, _ = jax.lax.scan(sweep, vec0, None, length=cfg.solver_iters)
    vec = jnp.where(jnp.all(jnp.isfinite(vec)), vec, vec0)
    beta = with_q_vector(q.beta, vec, cfg)

    # the greedy force of eq. 8 at the buffer's states, which the action ELM learns (and,
    # for the single head, the second output F as the force change toward it)
    a_hat = levels[jnp.argmax(_q_of(rep.h_s, levels, vec, cfg), axis=1)]
    k = rep.h_actor.shape[1]
    a_beta = jnp.linalg.solve(rep.gram_a + cfg.ridge * jnp.eye(k),
                              (rep.h_actor * w[:, None]).T @ a_hat[:, None])
    if cfg.q_head == "single":
        f_beta = elm.solve(h_sa, (a_hat - levels[rep.action])[:, None], cfg.ridge, w)[:, 0]
        beta = beta.at[:, 1].set(jnp.where(jnp.all(jnp.isfinite(f_beta)), f_beta, beta[:, 1]))
    q = q._replace(beta=beta)
    actor = actor._replace(beta=jnp.where(jnp.all(jnp.isfinite(a_beta)), a_beta, actor.beta))

    new = state._replace(q=q, actor=actor, pending_redraw=jnp.zeros((), bool))
    return _select_learned(active, new, state)._replace(replay=rep)
