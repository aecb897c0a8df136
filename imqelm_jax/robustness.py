"""Robustness of trained controllers: the paper's "good robust performance" claim, measured.

The paper (§4.2, §5) says the trained IM-Q-ELM controller shows good robust performance but
gives no test. Here a trained controller (any registry algorithm's pure greedy policy,
``module.act_greedy(agent_state, obs, agent_cfg)``, frozen: no learning during the test) is
run from the protocol's initial-state distribution for ``success_steps`` (15000) steps on
the robot (``envs.twip``) under one :class:`Condition`:

* a perturbed robot: body mass ``m``, axle-to-CoM distance ``L``, wheel radius ``R`` and
  the viscous frictions ``f_m, f_w`` as factors of nominal, inertias rescaled consistently
  (``envs.twip.scaled_params``: ``J_theta ~ m L^2``, ``J_phi, J_roll ~ m``, ``J_w ~ R^2``);
* the motors (the robot as built, ``nxtway``): the motor constants ``K_t, K_b`` as a
  factor of nominal while the driver converts with the nominal ones, and the battery's
  voltage (``envs.twip.motor_params``);
* sensor noise: Gaussian, std ``noise_theta`` (rad) and ``noise_theta_dot`` (rad/s), added
  to the observation the controller sees, never to the physics, drawn afresh every step;
* pushes: one horizontal impulse of ``push`` N s at the body's centre of mass per window of
  ``Spec.push_interval`` steps, at a uniformly random step of the window, in a random
  direction (``envs.twip.push``: the velocities jump, the positions do not).

A trial *balances* when it lasts all ``Spec.steps`` steps without a fall (|theta| past the
threshold, or |x| off the floor area, as in training). A non-finite physical state, a
non-finite observation or a non-finite force level ends the trial as a failure and sets
``Outcome.nonfinite``, so a NaN is counted, reported, and never propagates.

Each trial also keeps its *chatter* (:func:`chatter`): the RMS of the true theta_dot and
of the applied force's change per step, reported only for trials that balance.

The settle test (Fig. 5) is here too: :func:`rollout` runs a frozen controller
from a stated initial state (:func:`at_rest`: a tilt, everything else zero) and records
theta, theta_dot and the force; :func:`settle_step` is the first step after which
|theta| stays inside a band to the end (none for a fall or a NaN).

Everything here is pure and unbatched except :func:`evaluate_batch`, the one place that
vmaps: controllers x conditions x trials (the settle rollouts are vmapped by their caller,
``benchmarks.sweep.frozen_eval``). Trial j uses ``keys[j]`` for every controller and
condition (initial state, noise, push times and signs), so conditions and algorithms are
compared on common random numbers.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable, Hashable, Sequence
from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from envs import twip
from imqelm_jax import algorithms, protocol, stats

_F32 = jnp.float32


class Condition(NamedTuple):
    """One test condition as numbers (a pytree: :func:`stack` a list and vmap over it).
    The defaults are the nominal robot with exact sensors and no pushes."""

    m: Any = 1.0  # body-mass factor
    L: Any = 1.0  # axle-to-CoM distance factor
    R: Any = 1.0  # wheel-radius factor
    friction: Any = 1.0  # factor on both viscous frictions f_m and f_w
    noise_theta: Any = 0.0  # std of the noise on the observed theta, rad
    noise_theta_dot: Any = 0.0  # std of the noise on the observed theta_dot, rad/s
    push: Any = 0.0  # size of each push: horizontal impulse at the body's CoM, N s
    motor: Any = 1.0  # factor on the motor constants K_t, K_b (envs.twip.motor_params)
    battery: Any = 1.0  # the battery's voltage over the nominal (envs.twip.V_NOMINAL)


class Spec(NamedTuple):
    """The static shape of a test (hashable: changing it recompiles)."""

    steps: int = 15000  # a trial balances when it lasts this many steps (protocol success)
    push_interval: int = 500  # one push per window of this many steps (500 = 5 s)
    block: int = 500  # steps per inner scan; the sensor noise is drawn once per block


#: the protocol's success length, one push per 5 s
DEFAULT_SPEC = Spec()


class Outcome(NamedTuple):
    steps: chex.Array  # int32 steps survived, the failing step included
    success: chex.Array  # bool: all Spec.steps steps without a fall
    nonfinite: chex.Array  # bool: the trial ended on a NaN / inf (a failure)
    # chatter of a balanced trial (NaN when it fell, :func:`chatter` defines them); None in
    # an Outcome built by hand without them
    rms_theta_dot: Any = None  # RMS of the true theta_dot over the trial's steps, rad/s
    rms_force_change: Any = None  # RMS of the applied force's change per step, N


class Case(NamedTuple):
    """A condition with the name of the sweep it belongs to and its size on that sweep's
    axis (relative change for the robot's parameters, sigma_theta in rad for the noise,
    N s for the pushes), for tables and figures."""

    group: str
    size: float
    condition: Condition

    @property
    def label(self) -> str:
        if self.group == "nominal":
            return "nominal"
        if self.group in PARAM_GROUPS:
            return f"{self.group} {100 * self.size:+.0f} %"
        if self.group == "motor":
            return f"motor K_t, K_b {100 * self.size:+.0f} %"
        if self.group == "battery":
            return f"battery {self.size:g} V"
        if self.group == "noise":
            c = self.condition
            return (f"noise {float(c.noise_theta):g} rad, {float(c.noise_theta_dot):g} rad/s")
        return f"push {self.size:g} N s"


#: robot-parameter sweeps: group name -> Condition field
PARAM_GROUPS = {"m": "m", "L": "L", "R": "R", "friction": "friction"}
GROUPS = ("nominal", *PARAM_GROUPS, "motor", "battery", "noise", "push")


#: the default test conditions (at least +-30 % on m, L, R and friction, sensor noise of
#: sigma_theta 0.005 and 0.01 rad, and pushes up to 0.02 N s, as the robustness claim asks)
PARAM_LEVELS = (0.1, 0.3)
NOISE_LEVELS = (0.001, 0.002, 0.005, 0.01, 0.02, 0.05)
NOISE_RATE_RATIO = 10.0
PUSH_LEVELS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.3)
#: the motor and battery conditions of a robot with a motor model (``back_emf`` > 0, the
#: robot as built): the motor constants +-20 % and the battery at 7.2 V and 8.4 V (six
#: AA cells, low and fresh); none on the torque-driven robot
MOTOR_LEVELS = (0.2,)
BATTERY_VOLTS = (7.2, 8.4)


def cases(param_levels: Sequence[float] = PARAM_LEVELS,
          noise_levels: Sequence[float] = NOISE_LEVELS,
          noise_rate_ratio: float = NOISE_RATE_RATIO,
          push_levels: Sequence[float] = PUSH_LEVELS,
          motor_levels: Sequence[float] = (),
          battery_volts: Sequence[float] = ()) -> list[Case]:
    """The test conditions, one factor at a time: nominal; each robot parameter at
    ``1 -+ level`` for every ``param_levels``; the motor constants at ``1 -+ level`` for
    every ``motor_levels`` and the battery at each of ``battery_volts`` (V); sensor noise
    with ``sigma_theta`` in ``noise_levels`` (rad) and ``sigma_theta_dot =
    noise_rate_ratio * sigma_theta`` (rad/s); pushes of every size in ``push_levels``
    (N s)."""
    out = [Case("nominal", 0.0, Condition())]
    for group, field in PARAM_GROUPS.items():
        for lv in sorted({-float(v) for v in param_levels} | {float(v) for v in param_levels}):
            out.append(Case(group, lv, Condition(**{field: 1.0 + lv})))
    for lv in sorted({-float(v) for v in motor_levels} | {float(v) for v in motor_levels}):
        out.append(Case("motor", lv, Condition(motor=1.0 + lv)))
    for v in battery_volts:
        out.append(Case("battery", float(v), Condition(battery=float(v) / twip.V_NOMINAL)))
    for s in noise_levels:
        out.append(Case("noise", float(s), Condition(noise_theta=float(s),
                                                     noise_theta_dot=noise_rate_ratio * s)))
    for s in push_levels:
        out.append(Case("push", float(s), Condition(push=float(s))))
    return out


def stack(conditions: Sequence[Condition]) -> Condition:
    """A list of conditions as one Condition of float32 arrays (leading axis: condition)."""
    return Condition(*(jnp.asarray([float(getattr(c, f)) for c in conditions], _F32)
                       for f in Condition._fields))


def robot(params: twip.TWIPParams, cond: Condition) -> twip.TWIPParams:
    """The perturbed robot of ``cond`` (factors 1: ``params`` unchanged in value)."""
    p = twip.scaled_params(params, m=cond.m, L=cond.L, R=cond.R, friction=cond.friction)
    return twip.motor_params(p, motor=cond.motor, battery=cond.battery)


def policy(algo: str, agent_cfg) -> Callable[[Any, chex.Array], chex.Array]:
    """The registry algorithm's trained controller ``(agent_state, obs) -> force level``:
    its pure greedy policy ``act_greedy``, with ``agent_cfg`` fixed."""
    module = algorithms.get(algo).module

    def act(agent_state, obs):
        return module.act_greedy(agent_state, obs, agent_cfg)

    return act


def _unused_key():
    """The key of a step whose returned reading is not used (evaluate and rollout read the
    state the controller acts on themselves; compiled away). Made when called: a key made
    at import would start JAX's backends before the sweep splits the host into devices."""
    return jax.random.key(0)


def _reading(key, s: twip.TWIPState, p: twip.TWIPParams) -> chex.Array:
    """What the controller sees of ``s``: the robot's sensors where it has them
    (``nxtway``, :func:`envs.twip.measure`), else the state itself."""
    if p.sensors:
        return twip.measure(key, twip.to_vector(s), p)
    return twip.observe(s)


class _Carry(NamedTuple):
    state: twip.TWIPState
    done: chex.Array
    nonfinite: chex.Array
    t: chex.Array
    block: chex.Array
    sum_thd2: chex.Array  # sum of theta_dot^2 over the steps taken
    sum_df2: chex.Array  # sum of (F_k - F_{k-1})^2 over steps 1, 2, ...
    force: chex.Array  # the force applied at the last step taken, N


def chatter(sum_thd2, sum_df2, steps, balanced):
    """The chatter of a trial of ``steps`` steps from its sums (``evaluate`` keeps them):
    ``rms_theta_dot = sqrt(sum_k theta_dot_k^2 / steps)`` over the true (not the observed)
    pitch rate at the start of every step, and ``rms_force_change = sqrt(sum_{k>=1} (F_k -
    F_{k-1})^2 / (steps - 1))`` over the force the motors applied
    (:func:`envs.twip.applied_force`: after the clip to the battery's limit), in N.
    NaN unless ``balanced``: a fallen trial (NaN included) has no chatter. Pure,
    unbatched."""
    n = jnp.maximum(jnp.asarray(steps, _F32), 1.0)
    nan = jnp.asarray(jnp.nan, _F32)
    return (jnp.where(balanced, jnp.sqrt(sum_thd2 / n), nan),
            jnp.where(balanced, jnp.sqrt(sum_df2 / jnp.maximum(n - 1.0, 1.0)), nan))


def evaluate(act: Callable, controller, cond: Condition, key: chex.PRNGKey,
             params: twip.TWIPParams, spec: Spec = DEFAULT_SPEC) -> Outcome:
    """One trial of one controller under one condition (pure, unbatched, jit-able).

    ``act(controller, obs) -> level`` is the controller (:func:`policy`); the level drives
    the robot through ``protocol.level_to_force`` as in training. ``params`` is the nominal
    robot; the initial state is ``twip.reset`` (the protocol's distribution) of the
    perturbed robot. Pushes come before the controller's sample: at step t the controller
    sees the pushed state, plus its sensor noise."""
    p = robot(params, cond)
    k_reset, k_noise, k_push, k_sense = (jax.random.fold_in(key, i) for i in range(4))
    _, s0 = twip.reset(k_reset, p)
    n_windows = -(-spec.steps // spec.push_interval)
    kp1, kp2 = jax.random.split(k_push)
    offsets = jax.random.randint(kp1, (n_windows,), 0, spec.push_interval)
    signs = jnp.where(jax.random.bernoulli(kp2, 0.5, (n_windows,)), 1.0, -1.0).astype(_F32)
    sigma = jnp.stack([jnp.asarray(cond.noise_theta, _F32),
                       jnp.asarray(cond.noise_theta_dot, _F32)])

    def one(c: _Carry, z):
        active = ~c.done & (c.t < spec.steps)
        w = jnp.minimum(c.t // spec.push_interval, n_windows - 1)
        hit = (c.t % spec.push_interval) == offsets[w]
        # where, not a product: an infinite push size must not turn "no push" into NaN
        s = twip.push(c.state, jnp.where(hit, signs[w] * cond.push, 0.0), p)
        obs = _reading(jax.random.fold_in(k_sense, c.t), s, p)
        obs = obs + jnp.concatenate([sigma * z, jnp.zeros((2,), _F32)])
        level = act(controller, obs)
        force = protocol.level_to_force(level, p)
        _, s2, _, fell, info = twip.step(_unused_key(), s, force, p)
        bad = info["nonfinite"] | ~jnp.all(jnp.isfinite(obs)) | ~jnp.isfinite(level)
        keep = lambda new, old: jnp.where(active, new, old)  # noqa: E731
        applied = twip.applied_force(force, p)  # what twip.step applies
        df = jnp.where(c.t > 0, applied - c.force, 0.0)
        return _Carry(
            state=jax.tree.map(keep, s2, c.state),
            done=c.done | (active & (fell | bad)),
            nonfinite=c.nonfinite | (active & bad),
            t=c.t + active.astype(jnp.int32),
            block=c.block,
            sum_thd2=keep(c.sum_thd2 + s.theta_dot**2, c.sum_thd2),
            sum_df2=keep(c.sum_df2 + df**2, c.sum_df2),
            force=keep(applied, c.force),
        ), None

    def block(c: _Carry) -> _Carry:
        # noise drawn as one block per spec.block steps: a counter-based draw per block,
        # not a key split per step (which caps a vmapped loop's speed; REFERENCES.md)
        z = jax.random.normal(jax.random.fold_in(k_noise, c.block), (spec.block, 2), _F32)
        c, _ = jax.lax.scan(one, c, z)
        return c._replace(block=c.block + 1)

    # a while loop, so a batch stops as soon as every trial in it has ended
    zero = jnp.zeros((), _F32)
    c = jax.lax.while_loop(
        lambda c: ~c.done & (c.t < spec.steps), block,
        _Carry(s0, jnp.zeros((), bool), jnp.zeros((), bool), jnp.zeros((), jnp.int32),
               jnp.zeros((), jnp.int32), zero, zero, zero))
    success = ~c.done & (c.t >= spec.steps)
    rms_thd, rms_df = chatter(c.sum_thd2, c.sum_df2, c.t, success)
    return Outcome(steps=c.t, success=success, nonfinite=c.nonfinite, rms_theta_dot=rms_thd,
                   rms_force_change=rms_df)


def evaluate_batch(act: Callable, controllers, conditions: Condition, keys: chex.PRNGKey,
                   params: twip.TWIPParams, spec: Spec = DEFAULT_SPEC) -> Outcome:
    """:func:`evaluate` over controllers (leading axis of every leaf of ``controllers``) x
    conditions (:func:`stack`) x trials (``keys``, shared by every controller and
    condition). Returns an Outcome of arrays shaped ``(controllers, conditions, trials)``.
    Jit it with ``act`` and ``spec`` fixed (:func:`make_evaluator`).

    One vmap over the flattened (controller, condition, trial) triples, not three nested
    ones: batching a ``while_loop`` re-batches its body at every level, and three levels
    took 2 to 3 s more to trace than one (the same results to the bit; the gathers of the
    controller leaves a policy does not read are dead code to XLA)."""
    n_c = jax.tree.leaves(controllers)[0].shape[0]
    n_k = jax.tree.leaves(conditions)[0].shape[0]
    n_t = keys.shape[0]
    ci, ki, ti = (jnp.ravel(i) for i in jnp.meshgrid(
        jnp.arange(n_c), jnp.arange(n_k), jnp.arange(n_t), indexing="ij"))

    def rows(tree, idx):
        return jax.tree.map(lambda x: x[idx], tree)

    def one(ctrl, cond, key):
        return evaluate(act, ctrl, cond, key, params, spec)

    out = jax.vmap(one)(rows(controllers, ci), rows(conditions, ki), keys[ti])
    return jax.tree.map(lambda x: x.reshape(n_c, n_k, n_t, *x.shape[1:]), out)


def make_evaluator(act: Callable, spec: Spec = DEFAULT_SPEC):
    """``jit(evaluate_batch)`` for one controller kind: ``fn(controllers, conditions, keys,
    params) -> Outcome`` (compiled once per batch shape)."""
    return jax.jit(lambda ctrl, conds, keys, params:
                   evaluate_batch(act, ctrl, conds, keys, params, spec))


#: compiled programs of :func:`shared`, by what their policy computes
_PROGRAMS: dict = {}


def policy_signature(act: Callable, controller) -> tuple:
    """What the policy ``act(controller, obs)`` computes, as a hashable key: its jaxpr on
    one controller (unbatched) and one observation, the values of the constants it closes
    over, and the controller's tree structure. Two policies with one signature are the
    same function (``im-q-elm``, ``q-elm`` and ``random-search`` differ in how they learn,
    not in their greedy policy), so one compiled program serves both."""
    closed = jax.make_jaxpr(act)(controller, jnp.zeros((twip.obs_size,), _F32))
    consts = tuple((a.dtype.str, a.shape, a.tobytes()) for a in map(np.asarray, closed.consts))
    return str(closed.jaxpr), consts, jax.tree.structure(controller)


def shared(kind: Hashable, act: Callable, controller, build: Callable[[Callable], Any]):
    """``build(act)`` (a jitted program over controllers of ``act``), built once per
    ``kind`` and :func:`policy_signature` in this process: the algorithms of a sweep whose
    controllers compute the same policy share its compile (seconds each on the CPU)."""
    key = (kind, policy_signature(act, controller))
    if key not in _PROGRAMS:
        _PROGRAMS[key] = build(act)
    return _PROGRAMS[key]


# ------------------------------------------------------------------ settle time (Fig. 5)


class Trace(NamedTuple):
    """A frozen controller's rollout from one initial state, sampled at the start of every
    step ``k`` (time ``k dt``): NaN from the step the robot fell (or hit a NaN) on."""

    theta: chex.Array  # (steps,) rad
    theta_dot: chex.Array  # (steps,) rad/s
    force: chex.Array  # (steps,) the force applied at step k (twip.applied_force), N
    fell: chex.Array  # bool: fell (|theta| or |x| past its threshold) or went non-finite
    nonfinite: chex.Array  # bool: a NaN / inf state, observation or force level


def at_rest(theta0, params: twip.TWIPParams) -> twip.TWIPState:
    """The stated initial state of the settle test: tilted by ``theta0`` rad, everything
    else zero (at rest, at the centre of the floor)."""
    return twip.from_vector(jnp.zeros((6,), _F32).at[0].set(jnp.asarray(theta0, _F32)), 0)


def rollout(act: Callable, controller, state0: twip.TWIPState, params: twip.TWIPParams,
            steps: int, key: chex.PRNGKey | None = None) -> Trace:
    """``steps`` steps of the frozen controller ``act(controller, obs) -> level`` on the
    robot ``params`` from ``state0`` (no pushes; exact sensors, or the robot's own where it
    has them, their noise from ``key``, default key 0), driving the robot as
    :func:`evaluate` does. Pure, unbatched, jit-able (``steps`` static)."""
    key = _unused_key() if key is None else key

    def one(carry, t):
        s, done, nonfinite = carry
        obs = _reading(jax.random.fold_in(key, t), s, params)
        level = act(controller, obs)
        force = protocol.level_to_force(level, params)
        _, s2, _, fell, info = twip.step(_unused_key(), s, force, params)
        bad = info["nonfinite"] | ~jnp.all(jnp.isfinite(obs)) | ~jnp.isfinite(level)
        nan = jnp.asarray(jnp.nan, _F32)
        row = (jnp.where(done, nan, s.theta), jnp.where(done, nan, s.theta_dot),
               jnp.where(done, nan, twip.applied_force(force, params)))
        s2 = jax.tree.map(lambda new, old: jnp.where(done, old, new), s2, s)
        return (s2, done | fell | bad, nonfinite | (~done & bad)), row

    init = (state0, jnp.zeros((), bool), jnp.zeros((), bool))
    (_, fell, nonfinite), (th, thd, f) = jax.lax.scan(one, init, jnp.arange(steps))
    return Trace(theta=th, theta_dot=thd, force=f, fell=fell, nonfinite=nonfinite)


def settle_step(theta: chex.Array, band) -> chex.Array:
    """The first step ``k`` after which ``|theta|`` stays inside ``band`` (strictly, as the
    reward's ``|theta| < 0.025``) to the end of the trace: 0 when it never leaves, -1 when
    the last sample is outside (never settled). A NaN sample is outside the band, so a
    trace that ends on a NaN (a fall, :class:`Trace`) never settles. Pure, unbatched."""
    theta = jnp.asarray(theta)
    inside = jnp.abs(theta) < band  # False for NaN
    k = jnp.arange(theta.shape[0], dtype=jnp.int32)
    last_out = jnp.max(jnp.where(inside, -1, k))
    return jnp.where(inside[-1], last_out + 1, -1).astype(jnp.int32)


def trace_settle_step(trace: Trace, band) -> chex.Array:
    """:func:`settle_step` of a rollout, -1 when it fell (even on its last step)."""
    return jnp.where(trace.fell, -1, settle_step(trace.theta, band)).astype(jnp.int32)


def trial_keys(seed: int, n: int) -> chex.PRNGKey:
    """Trial j's key ``fold_in(PRNGKey(seed), j)``."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.arange(n))


def summarize(out: Outcome) -> list[dict]:
    """Per condition (axis 1 of an Outcome shaped (controllers, conditions, trials)), host
    side: the fraction of all trials that balance with its 95 % Wilson interval (trials
    treated as independent), a cluster-bootstrap interval over controllers (the trials of
    one controller are correlated), a two-way bootstrap interval over controllers and
    trials (every controller runs the same trials, so their starts are a sample too: the
    most honest of the three, and the one the table prints), the
    fraction of controllers that balanced every trial, the count of trials that ended
    on a NaN, and the median chatter (:func:`chatter`) over the balanced trials."""
    success = np.asarray(out.success, bool)
    nonfinite = np.asarray(out.nonfinite, bool)
    steps = np.asarray(out.steps)
    rows = []
    for k in range(success.shape[1]):
        s = success[:, k, :]
        n, hits = int(s.size), int(s.sum())
        per_ctrl = s.mean(axis=1)
        boot = (stats.bootstrap_interval(per_ctrl, np.mean) if per_ctrl.size
                else (math.nan, math.nan))
        rows.append({
            "n_controllers": int(s.shape[0]),
            "n_trials": n,
            "n_balanced": hits,
            "fraction": hits / n if n else math.nan,
            "ci95_wilson": list(stats.wilson_interval(hits, n)),
            "ci95_cluster_bootstrap": list(boot),
            # the trials' initial states, noise and pushes are shared by every controller:
            # resampled too, they are what a table of few trials per controller hides
            "ci95_two_way_bootstrap": list(stats.two_way_bootstrap_interval(s)),
            "controllers_all_balanced": float(np.mean(s.all(axis=1))) if s.size else math.nan,
            "n_nonfinite": int(nonfinite[:, k, :].sum()),
            "steps_median": float(np.median(steps[:, k, :])) if n else math.nan,
            **_chatter_row(out, k, s),
        })
    return rows


def _chatter_row(out: Outcome, k: int, success: np.ndarray) -> dict:
    """Median chatter over the balanced trials of condition ``k`` (pooled over
    controllers), with percentile-bootstrap 95 % intervals over those trials."""
    row = {}
    for name in ("rms_theta_dot", "rms_force_change"):
        v = getattr(out, name)
        v = (np.full(success.shape, np.nan) if v is None
             else np.asarray(v, float)[:, k, :])
        v = v[success & np.isfinite(v)]
        row[f"{name}_median"] = float(np.median(v)) if v.size else math.nan
        row[f"{name}_median_ci95"] = list(stats.bootstrap_interval(v, np.median))
    return row


#: the trials of the chatter rollouts use keys fold_in(PRNGKey(this), j): the same initial
#: states for every algorithm (and the robustness module's default --eval-seed)
FROZEN_EVAL_SEED = 1

#: channels of the median controller's settle rollout kept in runs_<algo>.npz (Fig. 5)
SETTLE_TRACE = ("theta", "theta_dot", "force")


def frozen_eval(cfg, agents, success, frozen: dict | None):
    """The frozen evaluation of one algorithm's successful runs: each trained
    controller (``imqelm_jax.robustness.policy``, no learning) is run on the nominal robot

    * from the stated initial state (``frozen["theta0_rad"]`` tilt, at rest) for
      ``frozen["steps"]`` steps: its settle time is the first time after which |theta|
      stays inside ``protocol.settle_band`` to the end of the horizon; a controller that
      falls, hits a NaN or is outside the band at the end has none (not settled);
    * from ``frozen["chatter_trials"]`` initial states of the protocol's reset distribution
      (the same keys for every algorithm), for as many steps: its chatter is the median,
      over the trials it balances, of the RMS of theta_dot and of the force change per step
      (``imqelm_jax.robustness.chatter``).

    Returns (summary keys, per-run arrays over all runs, NaN where not evaluated or not
    defined, extra arrays for the runs file: the median controller's settle trace)."""
    import jax
    import jax.numpy as jnp

    success = np.asarray(success, bool)
    n = success.size
    per_run = {"settle_time_s": np.full(n, np.nan), "settle_fell": np.zeros(n, bool),
               "rms_theta_dot": np.full(n, np.nan), "rms_force_change": np.full(n, np.nan)}
    nan2 = [math.nan, math.nan]
    summary = {"settle_time_s_median": math.nan, "settle_time_s_median_ci95": nan2,
               "settled_fraction": math.nan, "settled_fraction_ci95": nan2, "n_settled": 0,
               "settle_median_run": -1, "rms_theta_dot_median": math.nan,
               "rms_theta_dot_median_ci95": nan2, "rms_force_change_median": math.nan,
               "rms_force_change_median_ci95": nan2, "chatter_fell_fraction": math.nan,
               "frozen_eval_s": 0.0}
    idx = np.flatnonzero(success)
    from envs.base import ROBOTS

    if frozen is None or cfg.env not in ROBOTS or idx.size == 0:
        return summary, per_run, {}
    t0 = time.perf_counter()
    _, params = protocol.env_params(cfg)
    dt, steps, band = float(params.dt), frozen["steps"], cfg.protocol.settle_band
    act = policy(cfg.algo, cfg.agent)
    host = jax.device_get(agents)
    # the successful controllers, padded with copies of the first (cut off below) to all
    # n runs rounded up to protocol.PAD_MULTIPLE: every algorithm's batch has one shape, so
    # that the algorithms whose greedy policies are one function share one compiled
    # program (shared), and a controller's rollout does not depend on how many others
    # succeeded (XLA:CPU rounds a partial vector of rows differently)
    size = -(-n // protocol.PAD_MULTIPLE) * protocol.PAD_MULTIPLE
    rows = np.concatenate([idx, np.full(size - idx.size, idx[0])])
    ctrl = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[rows]), host)
    s0 = at_rest(frozen["theta0_rad"], params)
    one = jax.tree.map(lambda x: x[0], ctrl)

    def settle_program(pol):
        def settle(c, s0, params, band):
            tr = rollout(pol, c, s0, params, steps)
            return tr, trace_settle_step(tr, band)

        return jax.jit(jax.vmap(settle, in_axes=(0, None, None, None)))

    settle_fn = shared(("settle", steps), act, one, settle_program)
    chatter = None
    if frozen["chatter_trials"]:
        spec = Spec(steps=steps, push_interval=steps)
        fn = shared(("evaluate", spec), act, one, lambda pol: make_evaluator(pol, spec))
        keys = trial_keys(frozen["chatter_seed"], frozen["chatter_trials"])
        # the chatter trials in a thread of their own, so that their program compiles on
        # the second core while the settle rollout's compiles here (the same programs)
        from concurrent.futures import ThreadPoolExecutor

        pool = ThreadPoolExecutor(max_workers=1)
        chatter = pool.submit(lambda: jax.device_get(
            fn(ctrl, stack([Condition()]), keys, params)))
        pool.shutdown(wait=False)
    traces, k = jax.device_get(settle_fn(ctrl, s0, params, jnp.asarray(band, jnp.float32)))
    traces = jax.tree.map(lambda x: np.asarray(x)[:idx.size], traces)
    k = np.asarray(k)[:idx.size]
    ok = k >= 0
    per_run["settle_time_s"][idx] = np.where(ok, k * dt, np.nan)
    per_run["settle_fell"][idx] = np.asarray(traces.fell)
    med, ci = stats.median_ci(k[ok] * dt)
    summary.update(settle_time_s_median=med, settle_time_s_median_ci95=ci,
                   settled_fraction=float(ok.mean()),
                   settled_fraction_ci95=list(stats.wilson_interval(int(ok.sum()), ok.size)),
                   n_settled=int(ok.sum()))
    # the median controller: the settled one at the middle of the sorted settle times
    # (the first successful run if none settled); its trace is Fig. 5's
    if ok.any():
        order = np.flatnonzero(ok)[np.argsort(k[ok], kind="stable")]
        j = int(order[(order.size - 1) // 2])
    else:
        j = 0
    summary["settle_median_run"] = int(idx[j])
    extra = {"settle_trace": np.stack([np.asarray(getattr(traces, c))[j]
                                       for c in SETTLE_TRACE], axis=-1),
             "settle_trace_channels": np.asarray(SETTLE_TRACE),
             "settle_trace_run": np.asarray(int(idx[j]))}
    if chatter is not None:
        out = jax.tree.map(lambda x: np.asarray(x)[:idx.size], chatter.result())
        bal = np.asarray(out.success)[:, 0, :]
        for name in ("rms_theta_dot", "rms_force_change"):
            v = np.where(bal, np.asarray(getattr(out, name))[:, 0, :], np.nan)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # a run that fell every trial
                per_ctrl = np.nanmedian(v, axis=1)
            per_run[name][idx] = per_ctrl
            med, ci = stats.median_ci(per_ctrl)
            summary[f"{name}_median"], summary[f"{name}_median_ci95"] = med, ci
        summary["chatter_fell_fraction"] = float(1.0 - bal.mean())
    summary["frozen_eval_s"] = time.perf_counter() - t0
    return summary, per_run, extra
