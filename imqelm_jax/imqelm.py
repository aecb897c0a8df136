"""IM-Q-ELM, the paper's learner: Q-learning whose two extreme learning machines are
solved in closed form, for one unbatched run (the protocol batches it). ``docs/algorithm.md``
maps each equation here and says why each choice was made; ``docs/ablations.md`` measures
them.

* S: the scaled observation ``x = [theta, theta_dot, x, x_dot] / obs_scale``.
* The action ELM Net(4, n, 1): ``u(s) = h_a(obs / actor_obs_scale) . beta_a`` (its own,
  wider input scale), fixed random hidden layer ``h_a``; its output, plus Gaussian
  exploration noise while learning, rounded to the nearest level of the action set A
  (``force_levels``, fractions of the robot's maximum force), is the force: p(s, a) of
  §3.1. The default 21 levels are a continuous force; ``(-1, 1)`` is bang-bang.
* The evaluation ELM Net(5, n, 2): hidden features ``h_q(x, abar(s))`` of the state and
  the behaviour policy's mean force ``abar(s)`` (:func:`mean_level`), two outputs V and F,
  ``Q(s, a) = V + (a - abar(s)) F``: V the evaluation of the state under the policy (eqs.
  2, 9), F the evaluation's slope in the driving force, which the exploration noise alone
  identifies (the centring on abar keeps it apart from V).
* Intrinsic reward (eqs. 1, 6): ``H = (1 - e^(-lam V)) / (1 + e^(-lam V))`` on the
  evaluation V(t) of the state reached, ``R = xi H + eta r``; a fall's evaluation is
  ``fall_scale`` times eq. 2's ``-1 / (1 - gamma)``.
* Evaluation ELM's output weights (eqs. 4, 5, 7): ``critic = "lstd"`` (default) the LSTD
  fixed point of the backup over the transitions seen (Bradtke & Barto 1996), old ones
  down-weighted by ``critic_forgetting``, kept as A^-1 and b and updated by
  Sherman-Morrison, the weights moved by kappa toward ``A^-1 b``; LSTD(lambda) (Boyan
  1999) with ``critic_lambda`` > 0 (the preset's 0.5): the eligibility trace in place of
  the features in A and b (0: eq. 4's one-step backup); ``"rls"`` the recursive
  least-squares (OS-ELM) fit to eq. 7's targets ``Q + kappa [R + gamma V' - Q]``.
* Action ELM's output weights: the recursive least-squares fit of ``u(s_t)`` to the
  improved action read off the updated evaluation ELM (eq. 8): ``u + actor_step F``
  (``actor_target = "gradient"``), or ``argmax_a Q(s_t, a)`` over A (``"greedy"``).
* One rank-one update of each a step, no gradient, no inner loop; with ``mirror`` a second
  for the mirrored transition ``(-s, -a, r, -s')``.
* Stalled learning: both ELMs re-drawn (new random hidden layers, output weights back to
  their prior) when the last ``stuck_history`` trials all lasted about as long
  (``stuck_diff``), the ELM reading of §4.1's "weight value and threshold value were reset".

Batch (Moore-Penrose) and recursive forms give the same weights
(``tests/imqelm_jax/test_imqelm.py``); :func:`window_solve` is the batch form.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from imqelm_jax import elm, motivation
from imqelm_jax.imqelm_config import OBS_SIZE, IMQELMConfig, validate
from imqelm_jax.types import Learner, StepInfo

__all__ = ["IMQELMConfig", "validate"]  # the learner's config, defined beside it
#: the plain form (``intrinsic`` false: ``effective_xi`` 0) computes what the IM form
#: computes at xi = 0, bit for bit, so the two can run as one program with xi traced
#: (``protocol.shared_program``; tests/imqelm_jax/test_protocol.py)
PLAIN_IS_XI_ZERO = True
#: the action ELM's hidden thresholds ~ U[-b, b] (its own; the evaluation ELM's are the
#: config's ``bias_range``)
ACTOR_BIAS_RANGE = 1.0


class IMQELMState(NamedTuple):
    q: elm.ELM  # evaluation ELM Net(5, n, 2): beta[:, 0] -> V, beta[:, 1] -> F
    actor: elm.ELM  # action ELM Net(4, n, 1)
    q_rls: elm.RLSState  # the recursive solve of Q's 2(n + 1) output weights
    actor_rls: elm.RLSState
    trial_t: chex.Array  # int32 steps of the current trial
    t: chex.Array  # int32 steps of the run (the exploration noise's counter)
    sigma: chex.Array  # the exploration noise's std now
    lengths: chex.Array  # (stuck_history,) int32 latest trials' lengths, oldest first
    key: chex.PRNGKey  # for the re-draws
    kept: Kept | None = None  # the ELMs kept from a long trial (keep_after > 0 only)
    # (2, 2(n + 1)) LSTD(lambda)'s eligibility traces, of the transitions and of their
    # mirrors (critic_lambda > 0 only)
    trace: chex.Array | None = None


class Kept(NamedTuple):
    """Both ELMs as a trial that reached ``keep_after`` steps had them."""

    q: elm.ELM
    actor: elm.ELM
    q_rls: elm.RLSState
    actor_rls: elm.RLSState
    has: chex.Array  # bool: a kept state waits to be restored


def _draw(key: chex.PRNGKey, cfg: IMQELMConfig):
    """Fresh random hidden layers for both ELMs, output weights at their priors (Q: 0; the
    action ELM: U[-actor_init, actor_init], a random controller) and fresh RLS states."""
    kq, ka, kb = jax.random.split(key, 3)
    n, k = cfg.n_hidden, cfg.n_hidden + 1
    q = elm.init(kq, OBS_SIZE + 1, n, 2, cfg.weight_range, cfg.bias_range)
    actor = elm.init(ka, OBS_SIZE, n, 1, cfg.weight_range, ACTOR_BIAS_RANGE)
    beta_a = jax.random.uniform(kb, (k, 1), jnp.float32, -cfg.actor_init, cfg.actor_init)
    beta_a = beta_a.at[-1].set(0.0)
    actor = actor._replace(beta=beta_a)
    q_rls = elm.rls_init(2 * k, 1, cfg.ridge)
    a_rls = elm.rls_init(k, 1, cfg.ridge)._replace(beta=beta_a)
    return q, actor, q_rls, a_rls


def init(key: chex.PRNGKey, cfg: IMQELMConfig) -> IMQELMState:
    kd, kr = jax.random.split(key)
    q, actor, q_rls, a_rls = _draw(kd, cfg)
    return IMQELMState(q=q, actor=actor, q_rls=q_rls, actor_rls=a_rls,
                       trial_t=jnp.zeros((), jnp.int32), t=jnp.zeros((), jnp.int32),
                       sigma=jnp.asarray(cfg.actor_noise, jnp.float32),
                       lengths=jnp.zeros((cfg.stuck_history,), jnp.int32), key=kr,
                       kept=Kept(q, actor, q_rls, a_rls, jnp.zeros((), bool))
                       if cfg.keep_after else None,
                       trace=_fresh_trace(cfg))


def _traced(cfg: IMQELMConfig) -> bool:
    """Whether the evaluation ELM's solve is LSTD(lambda) with a trace (lambda > 0, the
    recursive LSTD)."""
    return bool(cfg.critic_lambda) and cfg.critic == "lstd"


def _fresh_trace(cfg: IMQELMConfig):
    """Both traces at zero (None without LSTD(lambda)'s trace: :func:`_traced`)."""
    if not _traced(cfg):
        return None
    return jnp.zeros((2, 2 * (cfg.n_hidden + 1)), jnp.float32)


# ------------------------------------------------------------------ evaluation and policy

def _scale(obs, cfg: IMQELMConfig):
    return obs / jnp.asarray(cfg.obs_scale, jnp.float32)


def _actor_scale(obs, cfg: IMQELMConfig):
    return obs / jnp.asarray(cfg.actor_obs_scale or cfg.obs_scale, jnp.float32)


def _levels(cfg: IMQELMConfig):
    return jnp.asarray(cfg.force_levels, jnp.float32)


def q_features(q: elm.ELM, obs, level, cfg: IMQELMConfig):
    """h_q at (s, a), shape (n + 1,)."""
    x = jnp.concatenate([_scale(obs, cfg), cfg.action_input_gain * level[None]])
    return elm.features(q, x, cfg.activation)


def phi(h, level):
    """The regressors of ``Q = V + a F`` at features ``h`` (..., k): ``[h, a h]``."""
    return jnp.concatenate([h, level[..., None] * h], axis=-1)


def q_vector(beta):
    """Q's output weights flattened to match :func:`phi` (V's column, then F's)."""
    return jnp.concatenate([beta[:, 0], beta[:, 1]])


def q_beta(vec, k: int):
    return jnp.stack([vec[:k], vec[k:]], axis=1)


def actor_output(actor: elm.ELM, obs, cfg: IMQELMConfig):
    """The action ELM's output u(s) (unclipped)."""
    return jnp.sum(elm.features(actor, _actor_scale(obs, cfg), cfg.activation)
                   * actor.beta[:, 0])


def _nearest(u, cfg: IMQELMConfig):
    return jnp.argmin(jnp.abs(_levels(cfg) - u)).astype(jnp.int32)


def _committed(state: IMQELMState, cfg: IMQELMConfig):
    """``commit_after``: the trial has lasted that many steps, so that its rest is neither
    explored (:func:`act`) nor learned (:func:`observe`)."""
    return state.trial_t >= cfg.commit_after


def act(state: IMQELMState, obs, u, cfg: IMQELMConfig):
    """The action ELM's force plus Gaussian noise (std ``actor_noise``, from the uniform
    ``u`` through the inverse normal CDF), rounded to the nearest level of A; no noise
    once the trial has lasted ``commit_after`` steps."""
    z = jax.scipy.special.ndtri(jnp.clip(u, 1e-6, 1 - 1e-6))
    noise = state.sigma * z
    if cfg.commit_after:
        noise = jnp.where(_committed(state, cfg), 0.0, noise)
    idx = _nearest(actor_output(state.actor, obs, cfg) + noise, cfg)
    return idx, _levels(cfg)[idx]


def act_greedy(state: IMQELMState, obs, cfg: IMQELMConfig):
    """The trained controller: the action ELM's force rounded to A."""
    return _levels(cfg)[_nearest(actor_output(state.actor, obs, cfg), cfg)]


# ------------------------------------------------------------------ learning

def mean_level(u, sigma, cfg: IMQELMConfig):
    """abar(s): the expected force level of the behaviour policy at actor output ``u``
    (Gaussian noise of std ``actor_noise``, rounded to the nearest level); the nearest
    level itself without noise."""
    levels = _levels(cfg)
    if cfg.actor_noise == 0:
        return levels[_nearest(u, cfg)]
    lv = np.sort(np.asarray(cfg.force_levels, np.float32))
    mids = 0.5 * (lv[1:] + lv[:-1])
    # sum_i lv_i (Phi(m_i) - Phi(m_{i-1})) = lv_max - sum_j (lv_{j+1} - lv_j) Phi(m_j);
    # Phi by one erf (no erfc branch): an absolute error of ~1e-7 is all a mean needs
    z = (mids - u) * (np.float32(np.sqrt(0.5)) / jnp.maximum(sigma, 1e-6))
    cdf = 0.5 + 0.5 * jax.lax.erf(z)
    return lv[-1] - jnp.sum((lv[1:] - lv[:-1]) * cdf)


def _value_force(q: elm.ELM, obs, abar, cfg: IMQELMConfig):
    """(V, F) at state ``obs``, the behaviour policy's mean level there ``abar``."""
    out = elm.predict(q, jnp.concatenate([_scale(obs, cfg), cfg.action_input_gain * abar[None]]),
                      cfg.activation)
    return out[0], cfg.f_scale * out[1]


def evaluation(q: elm.ELM, actor: elm.ELM, sigma, obs, cfg: IMQELMConfig):
    """(V, F, abar) at state ``obs`` for the advantage form."""
    abar = mean_level(actor_output(actor, obs, cfg), sigma, cfg)
    return (*_value_force(q, obs, abar, cfg), abar)


def _fall_value(cfg: IMQELMConfig):
    """A fall's evaluation: ``fall_scale`` times eq. 2's ``-1 / (1 - gamma)``."""
    return cfg.fall_scale * motivation.fallen_value(cfg.gamma)


def _reward(v_next, r_ex, cfg: IMQELMConfig):
    """(H, R): eq. 1 on the evaluation ``v_next`` of the state reached, eq. 6's R."""
    h = motivation.orientation(v_next, cfg.lam)
    return h, motivation.reward(h, r_ex, cfg.effective_xi, cfg.eta)


def _shrunk(f_s, cfg: IMQELMConfig):
    """F beyond ``actor_deadband`` (a soft threshold; F itself without one)."""
    if not cfg.actor_deadband:
        return f_s
    return jnp.sign(f_s) * jnp.maximum(jnp.abs(f_s) - cfg.actor_deadband, 0.0)


def _improved(u_now, f_s, abar, cfg: IMQELMConfig):
    """a*(s) (eq. 8) from the action ELM's output ``u_now`` and the evaluation's F there
    (within the band of :func:`_shrunk` of 0, the action ELM's own output)."""
    f_s = _shrunk(f_s, cfg)
    if cfg.actor_target == "gradient":
        a_star = u_now + cfg.actor_step * f_s
    else:
        levels = _levels(cfg)
        a_star = levels[jnp.argmax((levels - abar) * f_s)]
        if cfg.actor_deadband:
            a_star = jnp.where(f_s == 0, u_now, a_star)
    return jnp.clip(a_star, -cfg.actor_clip, cfg.actor_clip)


def lstd_update(rls: elm.RLSState, z, v, r_eff, forgetting):
    """One step of recursive LSTD (eqs. 4, 5; Bradtke & Barto 1996) on the evaluation
    ELM's solve: ``A <- forgetting A + z v^T``, ``b <- forgetting b + z r_eff``, with
    ``rls.p`` = A^-1 updated by Sherman-Morrison and ``rls.beta`` = b (2k, 1). ``z``: the
    regressor (LSTD(lambda): its eligibility trace), ``v = phi(s, a) - gamma phi(s')``.
    Returns the new state and the fixed point A^-1 b. The arithmetic every step of the
    closed-form learner does (``benchmarks.throughput`` times it alone: the ceiling of
    the learning loop)."""
    inv = rls.p / forgetting
    iu, vi = elm.matvec(inv, z), elm.vecmat(v, inv)
    inv = inv - jnp.outer(iu, vi * (1.0 / (1.0 + jnp.sum(vi * z))))
    b = forgetting * rls.beta[:, 0] + z * r_eff
    return elm.RLSState(beta=b[:, None], p=inv), elm.matvec(inv, b)


def _learn(state: IMQELMState, obs, level, r_ex, next_obs, terminal, cfg: IMQELMConfig,
           side: int = 0):
    """One recursive closed-form solve of each ELM for the transition ``(s, a, r, s')``
    (``level`` the applied force level). Returns the updated state (learned parts only)
    and the diagnostics (V(t), H, R, the TD error, u(s), a*(s)); with ``learn`` off, the
    state as it is and the diagnostics of the ELMs as they are. ``side`` picks the
    eligibility trace (0: the transition, 1: its mirror; ``critic_lambda`` > 0)."""
    levels = _levels(cfg)
    k = cfg.n_hidden + 1
    vec = q_vector(state.q.beta)
    u_s = actor_output(state.actor, obs, cfg)
    abar = mean_level(u_s, state.sigma, cfg)
    h_s = q_features(state.q, obs, abar, cfg)
    x_sa = phi(h_s, cfg.f_scale * (level - abar))
    v_prev = jnp.sum(h_s * state.q.beta[:, 0])
    v_n, f_n, abar_n = evaluation(state.q, state.actor, state.sigma, next_obs, cfg)
    v_boot = v_n if cfg.bootstrap == "mean" else v_n + jnp.max((levels - abar_n) * f_n)
    q_sa = jnp.sum(x_sa * vec)
    v_fall = _fall_value(cfg)
    v_next = jnp.where(terminal, v_fall, v_boot)
    h, big_r = _reward(v_next, r_ex, cfg)
    if not cfg.learn:
        # the no-learning controls: observe would drop any update, so none is computed;
        # a*(s) is read off the evaluation ELM as it is
        a_star = _improved(u_s, _value_force(state.q, obs, abar, cfg)[1], abar, cfg)
        return state, (v_next, h, big_r, motivation.td_error(r_ex, v_next, v_prev, cfg.gamma),
                       u_s, a_star)
    c_forget = cfg.critic_forgetting
    if cfg.critic == "rls":
        # eq. 7 (with eq. 6's R); the bootstrap after a fall is the fallen robot's value
        y = q_sa + cfg.kappa * (big_r + cfg.gamma * v_next - q_sa)
        q_rls = elm.rls_update_one(state.q_rls, x_sa, y[None], c_forget)
        q = state.q._replace(beta=q_beta(q_rls.beta[:, 0], k))
    else:
        # LSTD: A = sum phi (phi - gamma phi')^T + ridge I, b = sum phi R; A^-1 (p) by
        # Sherman-Morrison, b in beta; Q's weights move by kappa toward A^-1 b
        x_next = phi(q_features(state.q, next_obs, abar_n, cfg), jnp.zeros(()))
        x_next = jnp.where(terminal, 0.0, x_next)
        r_eff = big_r + jnp.where(terminal, cfg.gamma * v_fall, 0.0)
        v = x_sa - cfg.gamma * x_next
        # LSTD(lambda): A += z v^T, b += z R with the trace z in place of phi
        z = x_sa
        if _traced(cfg):
            z = cfg.gamma * cfg.critic_lambda * state.trace[side] + x_sa
            # the trial ends with a fall: its trace with it
            state = state._replace(trace=state.trace.at[side].set(
                jnp.where(terminal, 0.0, z)))
        q_rls, fixed = lstd_update(state.q_rls, z, v, r_eff, c_forget)
        q = state.q._replace(beta=q_beta(vec + cfg.kappa * (fixed - vec), k))

    # the improved action at s_t, read off the updated evaluation ELM (eq. 8)
    # (the action ELM has not changed, so abar(s) is the one above: not computed again)
    h_a = elm.features(state.actor, _actor_scale(obs, cfg), cfg.activation)
    u_now = jnp.sum(h_a * state.actor.beta[:, 0])
    _, f_s = _value_force(q, obs, abar, cfg)
    a_star = _improved(u_now, f_s, abar, cfg)
    a_rls = elm.rls_update_one(state.actor_rls, h_a, a_star[None], cfg.actor_forgetting)
    actor = state.actor._replace(beta=a_rls.beta)
    new = state._replace(q=q, actor=actor, q_rls=q_rls, actor_rls=a_rls)
    diag = (v_next, h, big_r, motivation.td_error(r_ex, v_next, v_prev, cfg.gamma), u_now,
            a_star)
    return new, diag


def observe(state: IMQELMState, obs, action, r_ex, next_obs, terminal, active,
            cfg: IMQELMConfig):
    """Steps 4 to 7 for one transition ``(s, a, r, s')``: V(t), H (eq. 1), R (eq. 6), the
    TD error (eq. 4), then one recursive closed-form solve of each ELM; with ``mirror``,
    a second one for the mirrored transition ``(-s, -a, r, -s')``, which the robot's
    fore-aft symmetry makes as real as the first. With ``rate_cost`` the extrinsic reward
    is first less ``rate_cost theta_dot'^2`` at the state reached."""
    f32 = jnp.float32
    level = _levels(cfg)[action]
    if cfg.rate_cost:
        r_ex = r_ex - cfg.rate_cost * next_obs[1] * next_obs[1]
    new, diag = _learn(state, obs, level, r_ex, next_obs, terminal, cfg)
    if cfg.mirror and cfg.learn:
        new, _ = _learn(new, -obs, -level, r_ex, -next_obs, terminal, cfg, side=1)
    v_next, h, big_r, td, u_now, a_star = diag
    # a sum is finite iff every term is (a NaN or an infinity carries through; a sum that
    # overflows counts as not finite too), and it reads each matrix once. With LSTD, Q's
    # weights are A^-1 b, a pass over the whole inverse: a non-finite entry of it makes
    # its row of A^-1 b non-finite (inf * 0 is NaN), so they stand in for the (2k, 2k)
    # inverse's own sum, one pass over it fewer a step
    critic = new.q.beta if cfg.critic == "lstd" else new.q_rls.p
    finite = jnp.isfinite(sum(jnp.sum(a) for a in (new.q_rls.beta, critic,
                                                    new.actor_rls.beta, new.actor_rls.p)))
    learned = finite & cfg.learn
    if cfg.commit_after:
        learned = learned & ~_committed(state, cfg)
    new = _tick(jax.tree.map(lambda a, b: jnp.where(learned, a, b), new, state), state,
                active, cfg)
    info = StepInfo(v=v_next.astype(f32), h=h.astype(f32), big_r=big_r.astype(f32),
                    td=td.astype(f32), r_in=motivation.internal_error(u_now, a_star).astype(f32))
    return new, info, None


def _tick(new: IMQELMState, state: IMQELMState, active, cfg: IMQELMConfig) -> IMQELMState:
    """The end of :func:`observe`: ``new`` (the learned state, or ``state`` where nothing
    was learned) with the step counters advanced and ``keep_after``'s copy taken, where
    ``active``; else ``state``."""
    new = new._replace(trial_t=state.trial_t + 1, t=state.t + 1)
    if cfg.keep_after:
        keep = new.trial_t == cfg.keep_after
        kept = Kept(new.q, new.actor, new.q_rls, new.actor_rls, jnp.ones((), bool))
        new = new._replace(kept=jax.tree.map(lambda a, b: jnp.where(keep, a, b), kept,
                                             state.kept))
    return jax.tree.map(lambda a, b: jnp.where(active, a, b), new, state)


def frozen_step(state: IMQELMState, cfg: IMQELMConfig):
    """Whether the run's next training step is frozen: the trial has lasted
    ``commit_after`` steps, so that :func:`act` gives :func:`act_greedy`'s force and
    :func:`observe` changes nothing but what :func:`skip_step` does (false without
    ``commit_after``). ``protocol.test_program`` "frozen" steps such a step in its frozen
    program, beside the test trials."""
    if not cfg.commit_after:
        return jnp.zeros((), bool)
    return _committed(state, cfg)


def skip_step(state: IMQELMState, active, cfg: IMQELMConfig) -> IMQELMState:
    """What :func:`observe` does to the state in a :func:`frozen_step`, without computing
    the update it would drop: the step counters (and ``keep_after``'s copy), where
    ``active``."""
    return _tick(state, state, active, cfg)


def end_trial(state: IMQELMState, active, cfg: IMQELMConfig) -> IMQELMState:
    """The cheap part of :func:`on_failure`: the trial's length into the history, the
    trial counter back to 0, the noise decayed (where ``active``)."""
    lengths = jnp.concatenate([state.lengths[1:], state.trial_t[None]])
    new = state._replace(trial_t=jnp.zeros((), jnp.int32), lengths=lengths,
                         sigma=jnp.maximum(state.sigma * cfg.noise_decay, cfg.min_noise),
                         trace=_fresh_trace(cfg))
    return jax.tree.map(lambda a, b: jnp.where(active, a, b), new, state)


def needs_redraw(state: IMQELMState, cfg: IMQELMConfig):
    """After :func:`end_trial`: whether learning has stalled (``reinit_when_stuck`` and the
    latest ``stuck_history`` trials all within ``stuck_diff`` steps of each other), so
    that both ELMs are to be re-drawn."""
    if not cfg.reinit_when_stuck:
        return jnp.zeros((), bool)
    return jnp.all(jnp.abs(jnp.diff(state.lengths)) <= cfg.stuck_diff)


def redraw(state: IMQELMState, cfg: IMQELMConfig) -> IMQELMState:
    """Both ELMs re-drawn from the run's own re-draw key
    (fresh hidden layers, output weights and RLS states at their priors), the key advanced,
    the trial history cleared.
    The protocol calls it only for the runs whose :func:`needs_redraw` holds after a fall
    (a batch-level gather, so that a step pays for the re-draws that happen, not for one
    per run)."""
    key, sub = jax.random.split(state.key)
    q, actor, q_rls, a_rls = _draw(sub, cfg)
    kept = state.kept
    if cfg.keep_after:  # a kept state is restored (once) instead of the fresh draw
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(kept.has, x, y), a, b)  # noqa: E731
        q, actor = pick(kept.q, q), pick(kept.actor, actor)
        q_rls, a_rls = pick(kept.q_rls, q_rls), pick(kept.actor_rls, a_rls)
        kept = kept._replace(has=jnp.zeros((), bool))
    return state._replace(q=q, actor=actor, q_rls=q_rls, actor_rls=a_rls, key=key,
                          lengths=jnp.zeros_like(state.lengths), kept=kept,
                          trace=_fresh_trace(cfg))


def on_failure(state: IMQELMState, active, cfg: IMQELMConfig) -> IMQELMState:
    """Ends the trial; with ``reinit_when_stuck``, re-draws both ELMs when the latest
    trials all lasted about as long: :func:`end_trial`, then :func:`redraw` where
    :func:`needs_redraw` (for one run; the protocol calls the three itself)."""
    new = end_trial(state, active, cfg)
    if not cfg.reinit_when_stuck:
        return new
    need = active & needs_redraw(new, cfg)
    return jax.tree.map(lambda a, b: jnp.where(need, a, b), redraw(new, cfg), new)


# ------------------------------------------------------------------ the batch form

def window_solve(h, t, ridge: float, forgetting: float, prior=None):
    """The batch form of the recursive solves: the ridge-regularised least squares over a
    window of samples ``h`` (n, k), targets ``t`` (n, m), sample i weighted by
    ``forgetting^(n - 1 - i)``, with the prior ``ridge forgetting^n |beta - prior|^2``:
    what :func:`elm.rls_update_one` reaches after the same n samples from
    ``P_0 = I / ridge``, ``beta_0 = prior``."""
    n, k = h.shape
    prior = jnp.zeros((k, t.shape[1]), h.dtype) if prior is None else prior
    w = forgetting ** jnp.arange(n - 1, -1, -1, dtype=h.dtype)
    reg = ridge * forgetting**n
    gram = (h * w[:, None]).T @ h + reg * jnp.eye(k, dtype=h.dtype)
    return jnp.linalg.solve(gram, (h * w[:, None]).T @ t + reg * prior)


LEARNER = Learner(name=__name__, init=init, act=act, act_greedy=act_greedy, observe=observe,
                  on_failure=on_failure, end_trial=end_trial, needs_redraw=needs_redraw,
                  redraw=redraw, frozen_step=frozen_step, skip_step=skip_step,
                  plain_is_xi_zero=PLAIN_IS_XI_ZERO)
