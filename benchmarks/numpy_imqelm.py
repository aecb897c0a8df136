"""A sequential NumPy implementation of the paper's learner, the closed-form IM-Q-ELM of
``imqelm_jax/imqelm.py`` (``im-q-elm``, its ablation ``q-elm`` and the ``random-search``
control), on the TWIP robot, one run at a time.

This is the baseline that ``benchmarks/throughput.py`` times the vectorised JAX learner
against: the same equations and the same protocol, written the way a NumPy user would
write them -- a Python loop over steps, float64 arrays, no JAX in the loop. The robot
and the protocol loop are ``benchmarks.numpy_robot``'s.

What it transcribes, per step, for ``imqelm.IMQELMConfig``'s defaults (the "paper" preset):

* the action: the action ELM's output ``u(s)`` (its input ``s / actor_obs_scale``, the
  evaluation ELM's ``s / obs_scale``) plus Gaussian noise of std ``sigma`` (the
  protocol's uniform through the inverse normal CDF), rounded to the nearest force level;
* the advantage form ``Q(s, a) = V + f_scale (a - abar(s)) F`` at the evaluation ELM's
  features of ``(s, abar(s))``, ``abar`` the behaviour policy's mean level;
* the evaluation ELM's recursive LSTD update (Sherman-Morrison on ``A^-1``, ``b`` decayed
  by ``critic_forgetting``, weights moved by ``kappa`` toward ``A^-1 b``; or with
  ``critic='rls'`` the RLS fit of the eq. 7 target), with eq. 1's H and eq. 6's R on
  ``V(s')`` (a fall valued ``fall_scale`` times ``-1/(1-gamma)``);
* the action ELM's RLS update toward ``u + actor_step F(s)`` (or the greedy level),
  clipped to ``actor_clip``, F shrunk by ``actor_deadband`` (a soft threshold);
* all of it twice with ``mirror``: the transition, then ``(-s, -a, r, -s')`` on the
  updated weights; an update with a non-finite result is dropped;
* after a fall: the noise decayed, and with ``reinit_when_stuck`` both ELMs re-drawn when
  the last ``stuck_history`` trials all lasted within ``stuck_diff`` steps of each other;
* the protocol of ``imqelm_jax.protocol._step``: trials, resets after a fall, failures,
  success after ``success_steps``, abandonment after ``max_failures`` or at ``max_steps``
  (the figures' traces are not kept: no result depends on them).

With ``learn=False`` (``random-search``) the updates are skipped, not computed and thrown
away: a NumPy user would not compute them.

Random numbers (hidden layers, uniforms, reset states) come from a
``numpy.random.Generator``; they do not reproduce JAX's streams.
``tests/benchmarks/test_numpy_imqelm.py`` checks the update against ``imqelm.observe`` on
the same weights and transitions.

    from benchmarks import numpy_imqelm
    numpy_imqelm.run(3000, seed=0)   # {'steps': 3000, 'failures': ..., 'wall_s': ...}

The config is ``imqelm.IMQELMConfig``; that dataclass lives in a module that imports JAX,
so passing no config imports it (the loop itself uses NumPy only).
"""

from __future__ import annotations

import math
import statistics
from dataclasses import replace
from typing import Any, NamedTuple

import numpy as np

from benchmarks.numpy_robot import Params, activate, fallen_value, run_protocol

_NORMAL = statistics.NormalDist()
_SQRT2 = math.sqrt(2.0)


def default_config():
    from imqelm_jax import imqelm

    return imqelm.IMQELMConfig()


class Hidden(NamedTuple):
    """One draw of both ELMs: fixed hidden layers and the action ELM's initial weights."""

    w_q: np.ndarray  # (5, n) evaluation ELM
    b_q: np.ndarray  # (n,)
    w_a: np.ndarray  # (4, n) action ELM
    b_a: np.ndarray  # (n,)
    beta_a: np.ndarray  # (n + 1,) the action ELM's initial output weights


def draw(rng: np.random.Generator, cfg) -> Hidden:
    """As ``imqelm._draw``: hidden layers U[-w, w], U[-b, b]; action weights
    U[-actor_init, actor_init], the bias weight 0."""
    n, wr, br = cfg.n_hidden, cfg.weight_range, cfg.bias_range
    w_q, b_q = rng.uniform(-wr, wr, (5, n)), rng.uniform(-br, br, n)
    w_a, b_a = rng.uniform(-wr, wr, (4, n)), rng.uniform(-br, br, n)
    beta_a = rng.uniform(-cfg.actor_init, cfg.actor_init, n + 1)
    beta_a[-1] = 0.0
    return Hidden(w_q, b_q, w_a, b_a, beta_a)


def _phi_cdf(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / _SQRT2))


#: the evaluation ELM's and the action ELM's state, hidden and output: what a re-draw
#: replaces and ``keep_after`` keeps
_CRITIC = ("w_q", "b_q", "q_vec", "q_b", "q_p")
_ACTOR = ("w_a", "b_a", "a_beta", "a_p")
_LEARNED = _CRITIC + _ACTOR


class Agent:
    """The closed-form learner's state for one run, and its per-step updates."""

    def __init__(self, cfg, hidden: Hidden, rng: np.random.Generator | None = None):
        self.cfg = cfg
        self.rng = np.random.default_rng(0) if rng is None else rng
        self.levels = np.asarray(cfg.force_levels, np.float64)
        self.sorted_levels = np.sort(self.levels)
        self.mids = 0.5 * (self.sorted_levels[1:] + self.sorted_levels[:-1])
        self.scale = np.asarray(cfg.obs_scale, np.float64)  # the evaluation ELM's input
        # the action ELM's own (imqelm._actor_scale; empty: obs_scale)
        self.actor_scale = np.asarray(cfg.actor_obs_scale or cfg.obs_scale, np.float64)
        self.k = cfg.n_hidden + 1
        self.xi = cfg.xi if cfg.intrinsic else 0.0
        self.v_fall = cfg.fall_scale * fallen_value(cfg.gamma)
        self.sigma = float(cfg.actor_noise)
        self.trial_t = 0
        self.t = 0
        self.lengths = np.zeros(cfg.stuck_history, np.int64)
        self.redraws = 0
        self.kept = None  # keep_after: both ELMs as a long trial had them
        self.set_weights(hidden)

    def set_weights(self, hidden: Hidden) -> None:
        """Both ELMs from ``hidden``, output weights at their priors (``imqelm._draw``)."""
        k, ridge = self.k, self.cfg.ridge
        self.w_q, self.b_q, self.w_a, self.b_a = (np.asarray(a, np.float64)
                                                  for a in hidden[:4])
        self.q_vec = np.zeros(2 * k)  # [V's column, F's column] of the evaluation ELM
        self.q_b = np.zeros(2 * k)  # LSTD's b (RLS: unused, q_vec is RLS's beta)
        self.q_p = np.eye(2 * k) / ridge  # LSTD's A^-1 (RLS: P)
        self.a_beta = np.asarray(hidden.beta_a, np.float64).copy()
        self.a_p = np.eye(k) / ridge
        self.z = np.zeros((2, 2 * k))  # LSTD(lambda)'s traces: transition, mirror

    # --- the nets
    def actor_features(self, obs: np.ndarray) -> np.ndarray:
        z = (obs / self.actor_scale) @ self.w_a + self.b_a
        return np.append(activate(z, self.cfg.activation), 1.0)

    def q_features(self, obs: np.ndarray, level: float) -> np.ndarray:
        z = ((obs / self.scale) @ self.w_q[:4] + self.cfg.action_input_gain * level * self.w_q[4]
             + self.b_q)
        return np.append(activate(z, self.cfg.activation), 1.0)

    def mean_level(self, u: float) -> float:
        """abar: the behaviour policy's expected level at actor output ``u``."""
        if self.cfg.actor_noise == 0:
            return float(self.levels[np.argmin(np.abs(self.levels - u))])
        sigma = max(self.sigma, 1e-6)
        cdf = [_phi_cdf((m - u) / sigma) for m in self.mids]
        edges = np.array([0.0, *cdf, 1.0])
        return float(self.sorted_levels @ np.diff(edges))

    def evaluation(self, q_vec: np.ndarray, obs: np.ndarray):
        """(V, F, abar, h_q) at ``obs`` under the action ELM's current weights."""
        abar = self.mean_level(float(self.actor_features(obs) @ self.a_beta))
        h = self.q_features(obs, abar)
        k = self.k
        return float(h @ q_vec[:k]), self.cfg.f_scale * float(h @ q_vec[k:]), abar, h

    # --- step 3: the action
    def act(self, obs: np.ndarray, u: float) -> int:
        z = _NORMAL.inv_cdf(min(max(u, 1e-6), 1 - 1e-6))
        if self.committed:
            z = 0.0
        out = float(self.actor_features(obs) @ self.a_beta) + self.sigma * z
        return int(np.argmin(np.abs(self.levels - out)))

    def act_greedy(self, obs: np.ndarray) -> float:
        out = float(self.actor_features(obs) @ self.a_beta)
        return float(self.levels[np.argmin(np.abs(self.levels - out))])

    # --- steps 4 to 7: the learning update
    def learn(self, obs, level: float, r_ex: float, next_obs, terminal: bool,
              side: int = 0) -> None:
        """One update of each ELM for ``(s, a, r, s')`` (``imqelm._learn``; ``side`` the
        trace: 0 the transition's, 1 its mirror's)."""
        c, k = self.cfg, self.k
        vec = self.q_vec
        abar = self.mean_level(float(self.actor_features(obs) @ self.a_beta))
        h_s = self.q_features(obs, abar)
        x_sa = np.concatenate([h_s, c.f_scale * (level - abar) * h_s])
        v_n, f_n, abar_n, h_n = self.evaluation(vec, next_obs)
        v_boot = v_n if c.bootstrap == "mean" else v_n + float(np.max((self.levels - abar_n)
                                                                      * f_n))
        v_next = self.v_fall if terminal else v_boot
        big_r = self.xi * math.tanh(0.5 * c.lam * v_next) + c.eta * r_ex  # eqs. 1, 6
        lam = c.critic_forgetting
        if c.critic == "rls":
            q_sa = float(x_sa @ vec)
            y = q_sa + c.kappa * (big_r + c.gamma * v_next - q_sa)  # eq. 7
            q_vec, q_p = _rls(vec, self.q_p, x_sa, y, lam)
            q_b = self.q_b
        else:
            # LSTD: the bootstrap's regressors at (s', abar(s')) carry no F (a = abar); a
            # fall's value enters the reward instead
            x_next = np.zeros(2 * k) if terminal else np.concatenate([h_n, np.zeros(k)])
            r_eff = big_r + (c.gamma * self.v_fall if terminal else 0.0)
            inv = self.q_p / lam
            v = x_sa - c.gamma * x_next
            z = c.gamma * c.critic_lambda * self.z[side] + x_sa  # LSTD(lambda)'s trace
            iu = inv @ z
            vi = v @ inv
            q_p = inv - np.outer(iu, vi) / (1.0 + vi @ z)
            q_b = lam * self.q_b + z * r_eff
            self.z[side] = 0.0 if terminal else z
            q_vec = vec + c.kappa * (q_p @ q_b - vec)

        # the improved action at s, read off the updated evaluation ELM (eq. 8)
        h_a = self.actor_features(obs)
        u_now = float(h_a @ self.a_beta)
        _, f_s, abar2, _ = self.evaluation(q_vec, obs)
        band = c.actor_deadband
        has_band = bool(band)
        if has_band:  # only the part of F beyond it
            f_s = float(np.sign(f_s) * max(abs(f_s) - band, 0.0))
        if c.actor_target == "gradient":
            a_star = u_now + c.actor_step * f_s
        elif has_band and f_s == 0:
            a_star = u_now
        else:
            a_star = float(self.levels[np.argmax((self.levels - abar2) * f_s)])
        a_star = min(max(a_star, -c.actor_clip), c.actor_clip)
        a_beta, a_p = _rls(self.a_beta, self.a_p, h_a, a_star, c.actor_forgetting)
        self.q_vec, self.q_p, self.q_b, self.a_beta, self.a_p = q_vec, q_p, q_b, a_beta, a_p

    def observe(self, obs, action: int, r_ex: float, next_obs, terminal: bool) -> None:
        """``imqelm.observe``: the update, then (``mirror``) the mirrored transition's on
        the updated weights; dropped whole when anything came out non-finite."""
        if self.cfg.learn and not self.committed:
            saved = (self.q_vec, self.q_p, self.q_b, self.a_beta, self.a_p, self.z.copy())
            level = float(self.levels[action])
            if self.cfg.rate_cost:  # imqelm.observe: the reward less the rate's cost
                r_ex = r_ex - self.cfg.rate_cost * float(next_obs[1]) ** 2
            with np.errstate(all="ignore"):  # a blow-up is dropped below
                self.learn(obs, level, r_ex, next_obs, terminal)
                if self.cfg.mirror:
                    self.learn(-obs, -level, r_ex, -next_obs, terminal, side=1)
            if not all(np.all(np.isfinite(a)) for a in (self.q_b if self.cfg.critic == "lstd"
                                                        else self.q_vec, self.q_p,
                                                        self.a_beta, self.a_p)):
                self.q_vec, self.q_p, self.q_b, self.a_beta, self.a_p, self.z = saved
        self.trial_t += 1
        self.t += 1
        if self.cfg.keep_after and self.trial_t == self.cfg.keep_after:
            self.kept = {n: np.copy(getattr(self, n)) for n in _LEARNED}

    def on_failure(self) -> None:
        c = self.cfg
        self.lengths = np.append(self.lengths[1:], self.trial_t)
        self.trial_t = 0
        self.sigma = max(self.sigma * c.noise_decay, c.min_noise)
        self.z = np.zeros_like(self.z)  # a trace lives within its trial
        if c.reinit_when_stuck and np.all(np.abs(np.diff(self.lengths)) <= c.stuck_diff):
            hidden = draw(self.rng, c)  # drawn either way, as imqelm.redraw splits its key
            if self.kept is None:
                self.set_weights(hidden)
            else:  # keep_after: the kept ELMs restored, once
                for n, v in self.kept.items():
                    setattr(self, n, v)
                self.kept = None
            self.lengths = np.zeros_like(self.lengths)
            self.redraws += 1

    @property
    def committed(self) -> bool:
        """``imqelm._committed``: the trial has lasted ``commit_after`` steps (> 0)."""
        return bool(self.cfg.commit_after) and self.trial_t >= self.cfg.commit_after

    @property
    def q_beta(self) -> np.ndarray:
        """The evaluation ELM's output weights in ``elm.ELM.beta``'s layout ``(k, 2)``."""
        return np.stack([self.q_vec[: self.k], self.q_vec[self.k:]], axis=1)


def _rls(beta: np.ndarray, p: np.ndarray, h: np.ndarray, t: float, forgetting: float):
    """``elm.rls_update_one`` for one output."""
    p = p / forgetting
    ph = p @ h
    gain = ph / (1.0 + h @ ph)
    p = p - np.outer(gain, ph)
    p = 0.5 * (p + p.T)
    return beta + gain * (t - h @ beta), p


def run(n_steps: int, seed: int, cfg: Any = None, *, protocol: Any = None,
        env_overrides: tuple = (), record: bool = False) -> dict:
    """Runs the protocol for one run for ``n_steps`` steps (continuing across trials), or
    until the run is done, whichever comes first.

    ``cfg``: an ``imqelm.IMQELMConfig`` (default: its defaults, the "paper" preset's) or a
    whole ``config.Config`` (its agent, protocol and env overrides are used); ``protocol``:
    a ``config.ProtocolConfig`` (default: the config's, else §4.1's). Returns ``steps,
    failures, trial_lengths, wall_s`` (the loop's time), ``success``, ``done``,
    ``nonfinite``, ``redraws`` and the learned ``q_beta`` and ``actor_beta``; with
    ``record`` also ``obs`` (steps, 4) and ``action`` (steps,)."""
    from imqelm_jax.config import Config, ProtocolConfig

    if cfg is None:
        cfg = default_config()
    if isinstance(cfg, Config):
        if cfg.env != "twip":
            raise NotImplementedError("the NumPy reference implements the twip env only")
        protocol = cfg.protocol if protocol is None else protocol
        env_overrides = cfg.env_overrides or env_overrides
        cfg = cfg.agent
    proto = ProtocolConfig() if protocol is None else protocol
    params = replace(Params(), **dict(env_overrides))
    rng = np.random.default_rng(seed)
    agent = Agent(cfg, draw(rng, cfg), rng)

    out = run_protocol(agent, n_steps, proto, params, rng, record)
    out.update(redraws=agent.redraws, q_beta=agent.q_beta, actor_beta=agent.a_beta.copy())
    return out
