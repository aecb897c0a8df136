"""The paper's learner's knobs (:class:`IMQELMConfig`) and their validation: every
field a preset or a documented study sets, with the measured reason for its default.
Imports no JAX, so that a config can be built, checked and stored without the learner
(:mod:`imqelm_jax.imqelm`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from imqelm_jax.checks import (
    ConfigError,
    check_bool,
    check_choice,
    check_int,
    check_number,
    check_tuple,
)

OBS_SIZE = 4
#: the activations an ELM's hidden layer may use (``imqelm_jax.elm.activate``)
ACTIVATIONS = ("bipolar_sigmoid", "tanh", "sigmoid", "relu")


@dataclass(frozen=True)
class IMQELMConfig:
    """The paper's values where it gives them (gamma, kappa, T, the nets' sizes, §3.3,
    §4.1); every other default is a measured choice (``docs/algorithm.md``)."""

    # --- eqs. 5, 7 ---
    gamma: float = 0.86
    kappa: float = 0.92
    # --- eqs. 1, 6: R = xi H + eta r_ex (the paper gives no values) ---
    intrinsic: bool = True  # False: the plain-RL ablation (xi ignored)
    # where H is linear (H ~ lam V / 2) the intrinsic term adds xi lam / 2 to the discount
    # of the evaluation (V = eta r + (gamma + xi lam / 2) V' + ...): xi 0.5, lam 0.25 keep
    # it at 0.92; at 0.985 and above runs were measured to lock into falling (docs/algorithm.md)
    xi: float = 0.5
    eta: float = 1.0
    lam: float = 0.25  # measured on seeds 0-95 (docs/algorithm.md)
    # --- the ELMs: action Net(4, n, 1), evaluation Net(5, n, 2) ---
    n_hidden: int = 8
    activation: str = "bipolar_sigmoid"
    weight_range: float = 2.0  # hidden weights ~ U[-w, w] on the scaled inputs
    # the evaluation ELM's hidden thresholds ~ U[-b, b] (the action ELM's:
    # :data:`ACTOR_BIAS_RANGE`)
    bias_range: float = 1.0
    # inputs are divided by these (theta rad, theta_dot rad/s, x m, x_dot m/s): the reward
    # band's width and a tenth of it per step, so that the random hidden units bend inside
    # the states a balancing robot visits (with Si & Wang's 12 deg, 120 deg/s they are
    # nearly linear there, and V cannot be peaked at the upright: the fit then sees no
    # action gap; docs/ablations.md). With x at 10 m (V nearly flat over the floor, as the
    # reward is) a quarter fewer falls, but less robust controllers (same doc)
    obs_scale: tuple[float, float, float, float] = (0.025, 0.25, 0.25, 0.25)
    # the action ELM's own input scale (empty: obs_scale). A balancing force is nearly
    # linear in the state; at the evaluation ELM's narrow scale the actor's random units
    # saturate a few degrees off upright, and the least-squares projection of the LQR
    # onto a random 8-unit draw balances in about half of the draws (docs/algorithm.md)
    actor_obs_scale: tuple[float, ...] = (0.1, 1.0, 1.0, 1.0)
    # the force level enters h_q as gain * level (0: the hidden layer sees the state only,
    # and the force enters through the (a - abar) F term)
    action_input_gain: float = 0.0
    # the export's name for the evaluation ELM's two outputs: its Q = V + a F differs from
    # V + (a - abar) F by a constant in a at each state, so the greedy force is the same
    q_head: str = "value_force"
    # --- action set A (fractions of max_force) and exploration ---
    # 21 levels from -1 to 1 (a continuous force in 0.1 steps of the limit): against
    # bang-bang, a tenth of the chatter and fewer falls (docs/ablations.md)
    force_levels: tuple[float, ...] = tuple(round(0.1 * i, 1) for i in range(-10, 11))
    behaviour: str = "actor"  # fixed: the action ELM acts (kept for the export)
    actor_noise: float = 0.5  # std of Gaussian noise on u(s) while learning, at the start
    noise_decay: float = 0.97  # multiplies the noise std after each fall
    # the noise's floor, in the same units (fractions of the force limit; 0.3 is three
    # levels of the default 21). F is fitted from this noise alone: at a floor of 0.1 its
    # estimate stayed so noisy that learning within a draw rarely took (one draw per run,
    # 256 seeds: 47.7 % of runs balance at 0.3, 35.2 % at 0.1; docs/ablations.md)
    min_noise: float = 0.3
    # the F regressor is f_scale (a - abar) h: a large scale weakens the ridge prior on F
    # (the action gap is O(T), Baird 1994; Tallec et al. 2019)
    f_scale: float = 1.0
    # the action ELM's output weights start ~ U[-r, r], except its bias, which starts at
    # 0: a drawn controller pushes no way at the upright (a constant push makes most
    # random controllers fall within 10 steps)
    actor_init: float = 1.0
    # --- the closed-form solves ---
    ridge: float = 1.0  # 1/C: the prior's weight (P_0 = I / ridge)
    critic_forgetting: float = 0.999
    # "rls": regression on the eq. 7 targets (recursive least squares); "lstd": the
    # fixed point of the eq. 4 backup over the samples (recursive LSTD, Bradtke & Barto 1996)
    critic: str = "lstd"
    # LSTD(lambda)'s trace decay (Boyan 1999; 0: the one-step LSTD of eq. 4): the update
    # regresses on the eligibility trace z_t = gamma lambda z_(t-1) + phi_t instead of
    # phi_t, so that a force's effect on the TD errors of the steps after it reaches its F
    # (at T = 0.01 s one step's action gap is O(T), Baird 1994), and an 8-unit V's error
    # in the state reached weighs less on the fit. The trace restarts with each trial
    # and each draw; the mirrored transitions keep a trace of their own. The recursive
    # LSTD's only (critic "rls" has no trace and ignores it). 0.5
    # with the stall window of 800 (256 seeds): median falls 10 -> 6, one draw
    # per run 48.8 -> 62.5 % (docs/ablations.md); under the robust preset it cost falls
    critic_lambda: float = 0.5
    actor_forgetting: float = 0.999
    actor_target: str = "gradient"  # "gradient": u + actor_step F; "greedy": argmax_a Q
    actor_step: float = 1.0
    # a* (eq. 8) is clipped to +-this (fractions of the force limit). F is linear in the
    # force (Q = V + (a - abar) F has no curvature in a), so the action ELM climbs it to
    # the clip wherever F is not 0: the clip sets how far beyond the level set the target
    # goes, and so how steep the fitted u(s) is where F changes sign. 2 (twice the
    # paper preset's largest level); on the robot as built, whose levels end at 0.25, 0.5:
    # a tenth of the chatter (docs/ablations.md)
    actor_clip: float = 2.0
    # the action ELM follows only the part of F beyond this (a soft threshold, in force
    # levels: F -> sign(F) max(0, |F| - actor_deadband)). F is fitted from the exploration
    # noise alone, so where the true slope is nil its estimate is noise, and an action ELM
    # that follows every estimate random-walks away from a controller that balances (the
    # tolerance of Si & Wang's action cycles plays this part in the gradient reading).
    # (0: every F is followed). 0.1, a force level's width, measured on 256
    # seeds: median falls 11 -> 9, frozen nominal 98.4 -> 99.8 % (docs/ablations.md)
    actor_deadband: float = 0.1
    # the extrinsic reward less rate_cost theta_dot'^2 (rad/s, as the robot reads it at the
    # state reached; 0: the paper's reward). Eq. 6's band reward cannot tell a force that
    # balances from one that balances by switching between the limits every step, which
    # keeps theta inside the band with theta_dot swinging; the cost makes that visible to
    # the evaluation ELM (docs/ablations.md)
    rate_cost: float = 0.0
    # a fall is valued fall_scale times eq. 2's -1/(1 - gamma) (see observe)
    fall_scale: float = 2.0
    bootstrap: str = "mean"  # V(s') under the policy ("mean") or max_a Q(s', a) ("max")
    # also learn from the mirrored transition (-s, -a, r, -s') (the robot is symmetric)
    mirror: bool = True
    # False: the output weights never change (the no-learning controls: random ELM actors)
    learn: bool = True
    # --- re-draw when learning stalls ---
    reinit_when_stuck: bool = True
    stuck_history: int = 2
    # 800 (200 before LSTD(lambda); with it, it takes the median falls from 7
    # to 6 on the default seeds, docs/ablations.md)
    stuck_diff: int = 800
    # > 0: when a trial reaches keep_after steps, both ELMs as they are then (output
    # weights and inverses) are kept; the next stall restores them, once, instead of a
    # fresh random draw (a draw that balanced that long is not thrown away for two short
    # trials after it; 0: every stall draws anew)
    keep_after: int = 0
    # > 0: once a trial has lasted commit_after steps, the rest of that trial is the
    # controller's own: no exploration noise and no update until it ends (0: explore and
    # learn throughout). A controller that has balanced that long otherwise falls, now
    # and then, to the noise it explores with and starts over; the noise cannot simply
    # be switched off while learning goes on, because it alone identifies F
    # (docs/ablations.md measures both). 5000 (50 s): with LSTD(lambda)
    # it takes the median falls from 7 to 6 on 1024 seeds (--seed 4; mean -1.3 +- 0.2,
    # paired), and a later commit leaves the controller refined longer than 1000 did
    commit_after: int = 5000
    solve_every: int = 64  # the protocol's block length

    #: a stored config (a checkpoint's, a results.json's) that lacks one of these fields was
    #: written before it existed, when the code behaved as this value, not as today's
    #: default (``config.from_dict``): a resumed sweep from before the deadband goes on
    #: without it (and one from before LSTD(lambda) and the commit with one-step LSTD and
    #: no commit)
    ABSENT_AS: ClassVar[dict] = {"actor_deadband": 0.0, "critic_lambda": 0.0,
                                 "commit_after": 0}
    #: fields an older config schema had, each -> (the schema that removed it, its old
    #: default): a stored config of an older schema with one at its old default loads
    #: (the field dropped), one at another value is refused (``config.from_dict``). Each
    #: an experiment measured and not kept (docs/ablations.md)
    REMOVED: ClassVar[dict] = {
        "im_form": (2, "paper"), "x_cost": (2, 0.0), "x_band": (2, 0.5),
        "noise_hold": (2, 1), "actor_deadband_se": (2, 0.0), "critic_trace_cap": (2, 0.0),
        "actor_trace_cap": (2, 0.0), "redraw_nets": (2, "both"),
        "stuck_max_len": (2, 1_000_000_000), "actor_bias_range": (2, 1.0),
        "solver": (2, "recursive"), "window": (2, 2048), "window_iters": (2, 1),
        "actor_zero_bias": (2, True),
    }

    @property
    def n_actions(self) -> int:
        return len(self.force_levels)

    @property
    def effective_xi(self) -> float:
        return self.xi if self.intrinsic else 0.0


def validate(cfg: IMQELMConfig, prefix: str = "agent.") -> IMQELMConfig:
    p = prefix
    check_number(p + "gamma", cfg.gamma, 0.0, 1.0, hi_open=True)
    check_number(p + "kappa", cfg.kappa, 0.0, 1.0, lo_open=True)
    check_bool(p + "intrinsic", cfg.intrinsic)
    check_number(p + "xi", cfg.xi, -10.0, 10.0)
    check_number(p + "eta", cfg.eta, -10.0, 10.0)
    check_number(p + "lam", cfg.lam, 0.0, 1e3, lo_open=True)
    check_int(p + "n_hidden", cfg.n_hidden, 1, 1024)
    check_choice(p + "activation", cfg.activation, ACTIVATIONS)
    check_number(p + "weight_range", cfg.weight_range, 0.0, 1e3, lo_open=True)
    check_number(p + "bias_range", cfg.bias_range, 0.0, 1e3)
    check_tuple(p + "obs_scale", cfg.obs_scale, OBS_SIZE, OBS_SIZE)
    for i, s in enumerate(cfg.obs_scale):
        check_number(f"{p}obs_scale[{i}]", s, 0.0, 1e6, lo_open=True)
    if cfg.actor_obs_scale != ():  # () means obs_scale
        check_tuple(p + "actor_obs_scale", cfg.actor_obs_scale, OBS_SIZE, OBS_SIZE)
        for i, s in enumerate(cfg.actor_obs_scale):
            check_number(f"{p}actor_obs_scale[{i}]", s, 0.0, 1e6, lo_open=True)
    check_number(p + "action_input_gain", cfg.action_input_gain, 0.0, 100.0)
    check_choice(p + "q_head", cfg.q_head, ("value_force",))
    check_tuple(p + "force_levels", cfg.force_levels, 2, 64)
    for i, f in enumerate(cfg.force_levels):
        check_number(f"{p}force_levels[{i}]", f, -1.0, 1.0)
    check_choice(p + "behaviour", cfg.behaviour, ("actor",))
    check_number(p + "actor_noise", cfg.actor_noise, 0.0, 10.0)
    check_number(p + "noise_decay", cfg.noise_decay, 0.0, 1.0, lo_open=True)
    check_number(p + "min_noise", cfg.min_noise, 0.0, 10.0)
    check_number(p + "actor_init", cfg.actor_init, 0.0, 1e3)
    check_number(p + "ridge", cfg.ridge, 0.0, 1e6, lo_open=True)
    check_number(p + "critic_forgetting", cfg.critic_forgetting, 0.0, 1.0, lo_open=True)
    check_number(p + "actor_forgetting", cfg.actor_forgetting, 0.0, 1.0, lo_open=True)
    check_choice(p + "critic", cfg.critic, ("rls", "lstd"))
    check_number(p + "critic_lambda", cfg.critic_lambda, 0.0, 1.0)
    check_choice(p + "actor_target", cfg.actor_target, ("gradient", "greedy"))
    check_choice(p + "bootstrap", cfg.bootstrap, ("mean", "max"))
    check_number(p + "f_scale", cfg.f_scale, 0.0, 1e6, lo_open=True)
    check_number(p + "fall_scale", cfg.fall_scale, 0.0, 1e3)
    check_number(p + "rate_cost", cfg.rate_cost, 0.0, 1e3)
    check_number(p + "actor_clip", cfg.actor_clip, 0.0, 1e3, lo_open=True)
    check_number(p + "actor_step", cfg.actor_step, 0.0, 1e3)
    check_number(p + "actor_deadband", cfg.actor_deadband, 0.0, 10.0)
    check_bool(p + "learn", cfg.learn)
    check_bool(p + "mirror", cfg.mirror)
    if cfg.mirror and sorted(cfg.force_levels) != sorted(-f for f in cfg.force_levels):
        raise ConfigError(f"{p}force_levels must be symmetric (each level's negative a level "
                          f"too) when {p}mirror is true; got {cfg.force_levels!r}")
    check_bool(p + "reinit_when_stuck", cfg.reinit_when_stuck)
    check_int(p + "stuck_history", cfg.stuck_history, 2, 1000)
    check_int(p + "stuck_diff", cfg.stuck_diff, 0, 1_000_000)
    check_int(p + "keep_after", cfg.keep_after, 0, 1_000_000_000)
    check_int(p + "commit_after", cfg.commit_after, 0, 1_000_000_000)
    check_int(p + "solve_every", cfg.solve_every, 1, 1_000_000)
    if not isinstance(cfg.force_levels, tuple) or len(set(cfg.force_levels)) < 2:
        raise ConfigError(f"{p}force_levels must hold at least 2 distinct levels, "
                          f"got {cfg.force_levels!r}")
    return cfg
