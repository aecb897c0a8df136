"""imqelm_jax.robustness: trained controllers under perturbed robots, sensor noise, pushes.

The controller under test is hand-made: bang-bang on the sign of an LQR gain times the
state (the rule REFERENCES.md reports balancing the robot), so that what is tested is the
evaluation, not a learner."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from envs import twip
from imqelm_jax import protocol
from imqelm_jax import robustness as rb

P = twip.default_params()


def _lqr_gain(params):
    A, B = (np.asarray(m, np.float64) for m in twip.linear_model(params))
    S = scipy.linalg.solve_continuous_are(A, B, np.diag([10.0, 1.0, 10.0, 1.0]), np.eye(1))
    return jnp.asarray(-(B.T @ S)[0], jnp.float32)  # F ~ k . obs


K = _lqr_gain(P)


def bang_bang(k, obs):
    """A controller ``(state, obs) -> level``: its state is the gain vector."""
    return jnp.where(k @ obs >= 0, 1.0, -1.0).astype(jnp.float32)


def _plain(k, key, params, steps):
    """The plain evaluation, written independently: reset as the protocol does, then
    ``steps`` env steps under the controller; returns steps survived and success."""
    _, s = twip.reset(jax.random.fold_in(key, 0), params)

    def body(carry, _):
        s, done, t = carry
        level = bang_bang(k, twip.observe(s))
        _, s2, _, d, _ = twip.step(None, s, protocol.level_to_force(level, params), params)
        s = jax.tree.map(lambda a, b: jnp.where(done, b, a), s2, s)
        return (s, done | d, t + (~done).astype(jnp.int32)), None

    (s, done, t), _ = jax.lax.scan(body, (s, jnp.zeros((), bool), jnp.zeros((), jnp.int32)),
                                   None, length=steps)
    return t, ~done


# ------------------------------------------------------------------ the robot's side


def test_scaled_params_keeps_the_inertias_consistent():
    # at the defaults the rescaled robot is the NXTway-GS robot built with those sizes
    a = twip.scaled_params(P, m=1.3, L=0.7, R=1.1, friction=0.5)
    b = twip.nxtway_params(m=0.6 * 1.3, H=0.144 * 0.7, R=0.04 * 1.1)
    for f in ("m", "L", "R", "J_theta", "J_phi", "J_roll", "J_w", "m_w", "f"):
        np.testing.assert_allclose(float(getattr(a, f)), float(getattr(b, f)), rtol=1e-6)
    np.testing.assert_allclose(float(a.f_m), 0.5 * P.f_m, rtol=1e-6)
    assert float(a.f_w) == 0.0  # nominal f_w is 0 (NXTway-GS): a factor leaves it 0
    # the motors are unchanged: the same torque limit, so less ground force on a bigger wheel
    np.testing.assert_allclose(float(a.max_force * a.R), P.max_force * P.R, rtol=1e-6)
    f = np.asarray(twip.force_to_torques(a.max_force, a))
    np.testing.assert_allclose(f, np.asarray(twip.force_to_torques(P.max_force, P)), rtol=1e-6)


def test_push_is_an_impulse_on_the_mass_matrix():
    s = twip.from_vector(jnp.asarray([0.1, 0.3, 0.2, -0.1, 0.0, 0.0]), 5)
    J = 0.07
    s2 = twip.push(s, J, P)
    # positions do not move, M(theta) dq = impulse * [1, L cos(theta)]
    assert (float(s2.theta), float(s2.x), int(s2.t)) == (float(s.theta), float(s.x), 5)
    m_xx, m_xt, m_tt, _, _ = twip._inertia(s.theta, P)
    dq = np.array([float(s2.x_dot - s.x_dot), float(s2.theta_dot - s.theta_dot)])
    M = np.array([[float(m_xx), float(m_xt)], [float(m_xt), float(m_tt)]])
    np.testing.assert_allclose(M @ dq, [J, J * P.L * np.cos(0.1)], rtol=1e-4)
    # from rest the kinetic energy it adds is (1/2) Q . dq, and a zero push changes nothing
    rest = twip.from_vector(jnp.zeros(6), 0)
    e = twip.energy(twip.to_vector(twip.push(rest, J, P)), P) - twip.energy(
        twip.to_vector(rest), P)
    q = np.array([J, J * P.L])
    np.testing.assert_allclose(float(e), 0.5 * q @ np.linalg.solve(M_at(0.0), q), rtol=1e-3)
    same = twip.push(s, 0.0, P)
    for a, b in zip(jax.tree.leaves(same), jax.tree.leaves(s), strict=True):
        np.testing.assert_array_equal(a, b)


def M_at(theta):
    m_xx, m_xt, m_tt, _, _ = twip._inertia(jnp.asarray(theta), P)
    return np.array([[float(m_xx), float(m_xt)], [float(m_xt), float(m_tt)]])


# ------------------------------------------------------------------ the evaluation


def test_hand_made_controller_balances_the_nominal_robot_for_the_protocol_length():
    out = jax.jit(lambda keys: jax.vmap(
        lambda k: rb.evaluate(bang_bang, K, rb.Condition(), k, P))(keys))(rb.trial_keys(0, 8))
    assert rb.DEFAULT_SPEC.steps == 15000
    assert np.all(np.asarray(out.success)) and np.all(np.asarray(out.steps) == 15000)
    assert not np.any(np.asarray(out.nonfinite))


def test_zero_perturbation_equals_the_plain_evaluation():
    # gains from balancing to hopeless, so that trials end at many different steps
    ctrls = K[None] * jnp.asarray([1.0, 0.3, 0.1, 0.03, -1.0])[:, None]
    keys = rb.trial_keys(3, 6)
    spec = rb.Spec(steps=2000, push_interval=300, block=128)
    nominal = [rb.Condition(), rb.Condition(m=1.0, L=1.0, R=1.0, friction=1.0,
                                            noise_theta=0.0, noise_theta_dot=0.0, push=0.0)]
    out = jax.jit(lambda c, k: rb.evaluate_batch(bang_bang, c, rb.stack(nominal), k, P,
                                                 spec))(ctrls, keys)
    plain_t, plain_ok = jax.jit(jax.vmap(jax.vmap(
        lambda c, k: _plain(c, k, P, spec.steps), in_axes=(None, 0)), in_axes=(0, None)))(
        ctrls, keys)
    for j in range(len(nominal)):
        np.testing.assert_array_equal(out.steps[:, j], plain_t)
        np.testing.assert_array_equal(out.success[:, j], plain_ok)
    steps = np.asarray(plain_t)
    assert steps.max() == spec.steps and steps.min() < 200  # the gains do span the range


def test_batch_is_the_unbatched_evaluation_on_common_random_numbers():
    ctrls = K[None] * jnp.asarray([1.0, 0.5])[:, None]
    conds = [rb.Condition(push=0.2), rb.Condition(noise_theta=0.02, noise_theta_dot=0.2),
             rb.Condition(m=1.3)]
    keys = rb.trial_keys(4, 3)
    spec = rb.Spec(steps=1500, push_interval=200, block=100)
    out = rb.evaluate_batch(bang_bang, ctrls, rb.stack(conds), keys, P, spec)
    assert out.steps.shape == (2, 3, 3)
    for i, j, t in [(0, 0, 2), (1, 1, 0), (1, 2, 1)]:
        one = rb.evaluate(bang_bang, ctrls[i], conds[j], keys[t], P, spec)
        assert int(one.steps) == int(out.steps[i, j, t])
        assert bool(one.success) == bool(out.success[i, j, t])


def test_success_falls_as_the_pushes_grow():
    sizes = [0.0, 0.1, 0.2, 0.3, 0.5, 1.0]
    conds = rb.stack([rb.Condition(push=s) for s in sizes])
    spec = rb.Spec(steps=3000, push_interval=250, block=250)
    out = jax.jit(lambda k: rb.evaluate_batch(bang_bang, K[None], conds, k, P, spec))(
        rb.trial_keys(5, 16))
    frac = np.asarray(out.success)[0].mean(axis=1)
    assert frac[0] == 1.0 and frac[-1] == 0.0, frac
    assert np.all(np.diff(frac) <= 0.15), frac  # monotone up to sampling noise
    steps = np.asarray(out.steps)[0].mean(axis=1)
    assert steps[-1] < steps[0] / 4


def test_robot_parameters_and_noise_reach_the_physics_and_the_sensor_only():
    # a 20 % weaker gain still balances nominally; far heavier, far noisier, it does not
    spec = rb.Spec(steps=3000, push_interval=500, block=250)
    conds = [rb.Condition(), rb.Condition(noise_theta=0.2, noise_theta_dot=2.0),
             rb.Condition(L=0.2)]
    out = rb.evaluate_batch(bang_bang, K[None], rb.stack(conds), rb.trial_keys(6, 4), P, spec)
    ok = np.asarray(out.success)[0]
    assert ok[0].all() and not ok[1].any()
    # a short body (L x 0.2) falls much faster than the LQR design point: it fails too
    assert not ok[2].all()


@pytest.mark.parametrize("cond", [rb.Condition(R=0.0),  # 1/R^2 in the mass matrix
                                  rb.Condition(noise_theta=float("nan")),
                                  rb.Condition(push=float("inf"))])
def test_nan_producing_condition_is_a_counted_failure(cond):
    spec = rb.Spec(steps=1000, push_interval=100, block=100)
    out = rb.evaluate_batch(bang_bang, K[None], rb.stack([rb.Condition(), cond]),
                            rb.trial_keys(7, 3), P, spec)
    assert np.asarray(out.success)[0, 0].all() and not np.asarray(out.nonfinite)[0, 0].any()
    assert not np.asarray(out.success)[0, 1].any()
    assert np.asarray(out.nonfinite)[0, 1].all()
    assert (np.asarray(out.steps)[0, 1] <= spec.push_interval).all()
    row = rb.summarize(out)[1]
    assert row["n_nonfinite"] == 3 and row["fraction"] == 0.0


def test_a_nan_controller_is_a_failure():
    def broken(k, obs):
        return jnp.where(obs[0] > 0, jnp.nan, 1.0)

    out = rb.evaluate(broken, K, rb.Condition(), jax.random.PRNGKey(0), P,
                      rb.Spec(steps=500, block=100))
    assert not bool(out.success) and bool(out.nonfinite)


def test_cases_and_summary():
    cs = rb.cases(param_levels=(0.1, 0.3), noise_levels=(0.01,), noise_rate_ratio=10.0,
                  push_levels=(0.1, 0.2))
    assert cs[0].group == "nominal" and cs[0].condition == rb.Condition()
    assert len(cs) == 1 + 4 * 4 + 1 + 2
    m = [c for c in cs if c.group == "m"]
    assert [c.size for c in m] == [-0.3, -0.1, 0.1, 0.3]
    assert [c.condition.m for c in m] == pytest.approx([0.7, 0.9, 1.1, 1.3])
    noise = next(c for c in cs if c.group == "noise").condition
    assert (noise.noise_theta, noise.noise_theta_dot) == pytest.approx((0.01, 0.1))
    assert [c.label for c in cs][:2] == ["nominal", "m -30 %"]
    # summary: 2 controllers x 1 condition x 4 trials, 5 of 8 balanced
    s = np.array([[[1, 1, 1, 1]], [[1, 0, 0, 0]]], bool)
    row = rb.summarize(rb.Outcome(np.where(s, 100, 3), s, np.zeros_like(s)))[0]
    assert (row["n_trials"], row["n_balanced"], row["n_controllers"]) == (8, 5, 2)
    assert row["fraction"] == 5 / 8 and row["controllers_all_balanced"] == 0.5
    lo, hi = row["ci95_wilson"]
    assert lo < 5 / 8 < hi


# ------------------------------------------------------------------ settle time and chatter


@pytest.mark.parametrize("theta,want", [
    ([0.1, 0.05, 0.02, 0.01, 0.0, 0.0], 2),  # enters the band at step 2 and stays
    ([0.0, 0.0, 0.0], 0),  # never leaves
    ([0.1, 0.01, 0.03, 0.01, 0.0], 3),  # enters at 1, re-leaves at 2: settles at 3
    ([0.1, 0.01, 0.0, 0.03], -1),  # inside, then out at the end: never settled
    ([0.1, 0.08, 0.06, 0.04], -1),  # never inside
    ([0.1, 0.01, 0.025, 0.0], 3),  # the band is strict: |theta| = 0.025 is outside
    ([-0.1, -0.01, 0.01, -0.02], 1),  # both signs
    ([0.1, 0.01, 0.0, np.nan], -1),  # a NaN (a fall) at the end: never settled
    ([0.1, np.nan, 0.01, 0.0], 2),  # a NaN sample counts as outside
])
def test_settle_step_on_hand_made_trajectories(theta, want):
    assert int(rb.settle_step(jnp.asarray(theta, jnp.float32), 0.025)) == want


def test_a_rollout_that_falls_never_settles_and_reads_nan_after_the_fall():
    zero = jnp.zeros((4,), jnp.float32)  # no control: the robot falls
    tr = rb.rollout(bang_bang, K, rb.at_rest(0.1, P), P, 400)
    assert not bool(tr.fell) and int(rb.trace_settle_step(tr, 0.025)) >= 0
    tr = rb.rollout(lambda k, obs: jnp.zeros((), jnp.float32), zero, rb.at_rest(0.1, P), P, 400)
    th = np.asarray(tr.theta)
    assert bool(tr.fell) and not bool(tr.nonfinite)
    k = int(np.argmax(~np.isfinite(th)))
    assert 0 < k < 400 and np.all(np.isnan(th[k:])) and np.all(np.isnan(np.asarray(tr.force)[k:]))
    assert abs(th[k - 1]) < P.theta_threshold  # the last sample before the fall is finite
    assert int(rb.trace_settle_step(tr, 0.025)) == -1
    # a controller that falls on the very last step of the horizon: not settled either
    tr = rb.rollout(lambda k, obs: jnp.zeros((), jnp.float32), zero, rb.at_rest(0.1, P), P, k)
    assert bool(tr.fell) and int(rb.trace_settle_step(tr, 1.0)) == -1


def test_a_nan_controller_in_a_rollout_is_a_fall_not_a_number():
    tr = rb.rollout(lambda k, obs: jnp.where(obs[0] < 0.05, jnp.nan, 1.0), K,
                    rb.at_rest(0.1, P), P, 200)
    assert bool(tr.fell) and bool(tr.nonfinite)
    assert int(rb.trace_settle_step(tr, 0.025)) == -1


def test_rollout_is_the_evaluation_without_noise_or_pushes():
    # same initial state, same controller: the same trajectory; the chatter evaluate keeps
    # as sums equals the RMS computed from the rollout's trace
    key = jax.random.PRNGKey(11)
    spec = rb.Spec(steps=600, push_interval=600, block=100)
    _, s0 = twip.reset(jax.random.fold_in(key, 0), P)
    ctrl = K * 0.6
    tr = rb.rollout(bang_bang, ctrl, s0, P, spec.steps)
    out = rb.evaluate(bang_bang, ctrl, rb.Condition(), key, P, spec)
    assert bool(out.success) and not bool(tr.fell)
    thd, f = np.asarray(tr.theta_dot, np.float64), np.asarray(tr.force, np.float64)
    np.testing.assert_allclose(float(out.rms_theta_dot), np.sqrt(np.mean(thd**2)), rtol=1e-4)
    np.testing.assert_allclose(float(out.rms_force_change), np.sqrt(np.mean(np.diff(f) ** 2)),
                               rtol=1e-4)
    assert float(out.rms_force_change) > 0.5  # bang-bang: the force flips between +-2 N


def test_chatter_is_nan_for_a_fallen_trial_and_summarised_over_balanced_ones():
    ctrls = K[None] * jnp.asarray([1.0, -1.0])[:, None]  # the second one falls at once
    out = rb.evaluate_batch(bang_bang, ctrls, rb.stack([rb.Condition()]), rb.trial_keys(2, 3),
                            P, rb.Spec(steps=300, block=100))
    ok = np.asarray(out.success)
    assert ok[0].all() and not ok[1].any()
    assert np.isfinite(np.asarray(out.rms_theta_dot)[0]).all()
    assert np.isnan(np.asarray(out.rms_theta_dot)[1]).all()
    assert np.isnan(np.asarray(out.rms_force_change)[1]).all()
    row = rb.summarize(out)[0]
    np.testing.assert_allclose(row["rms_theta_dot_median"],
                               np.median(np.asarray(out.rms_theta_dot)[0]), rtol=1e-6)
    lo, hi = row["rms_force_change_median_ci95"]
    assert lo <= row["rms_force_change_median"] <= hi
    # an Outcome without chatter (built by hand) summarises to NaN, not an error
    bare = rb.summarize(rb.Outcome(out.steps, out.success, out.nonfinite))[0]
    assert np.isnan(bare["rms_theta_dot_median"])


def test_on_the_built_robot_the_controller_sees_the_sensors():
    """nxtway: evaluate and rollout feed the controller the sensors' readings (noise from
    the trial's key), and the LQR balances there and settles from the stated tilt."""
    from envs import nxtway
    from imqelm_jax import lqr

    real = nxtway.default_params()
    gain = jnp.asarray(lqr.level_gain(real))
    spec = rb.Spec(steps=1000, push_interval=200)
    run = jax.jit(jax.vmap(lambda k: rb.evaluate(lqr.act, gain, rb.Condition(), k, real, spec)))
    out = run(rb.trial_keys(0, 16))
    assert np.all(np.asarray(out.success)) and not np.any(np.asarray(out.nonfinite))
    s0 = rb.at_rest(0.1, real)
    tr = rb.rollout(lqr.act, gain, s0, real, 300)
    assert not bool(tr.fell) and int(rb.settle_step(tr.theta, 0.025)) > 0
    # the controller's first reading of the state at rest is quantised: not the exact state
    first = jax.jit(lambda: rb._reading(jax.random.key(1), s0, real))()
    assert not np.array_equal(np.asarray(first), np.asarray(twip.observe(s0)))
    other = rb.rollout(lqr.act, gain, s0, real, 300, key=jax.random.key(5))
    assert not np.array_equal(np.asarray(tr.theta), np.asarray(other.theta))  # other noise


def test_policies_that_compute_the_same_function_share_one_compiled_program():
    """rb.shared: im-q-elm, q-elm and random-search differ in learning, not in their greedy
    policy, so their frozen evaluations share one build; another action set does not."""
    from dataclasses import replace

    from imqelm_jax import config as C
    from imqelm_jax import imqelm

    paper = C.preset("paper")
    cfgs = {a: C.for_algo(paper, a).agent for a in ("im-q-elm", "q-elm", "random-search")}
    assert cfgs["im-q-elm"] != cfgs["q-elm"] != cfgs["random-search"]
    state = imqelm.init(jax.random.PRNGKey(0), cfgs["im-q-elm"])
    sigs = {a: rb.policy_signature(rb.policy(a, c), state) for a, c in cfgs.items()}
    assert len(set(sigs.values())) == 1
    bang = replace(cfgs["q-elm"], force_levels=(-1.0, 1.0))
    assert rb.policy_signature(rb.policy("q-elm", bang), state) != sigs["q-elm"]
    # the same function with another constant (the actor's input scale) is another program
    wide = replace(cfgs["q-elm"], actor_obs_scale=(0.2, 1.0, 1.0, 1.0))
    assert rb.policy_signature(rb.policy("q-elm", wide), state) != sigs["q-elm"]
    built = []
    kind = ("test", object())  # a kind no other test builds

    def build(pol):
        built.append(pol)
        return len(built)

    got = [rb.shared(kind, rb.policy(a, c), state, build) for a, c in cfgs.items()]
    assert got == [1, 1, 1] and len(built) == 1
    assert rb.shared(kind, rb.policy("q-elm", bang), state, build) == 2


def test_motor_and_battery_cases_reach_the_motors():
    """The motor and battery conditions (the robot as built): labelled, at factor 1 the
    nominal robot, and they change what the LQR's same commands do."""
    from envs import nxtway
    from imqelm_jax import lqr

    cs = rb.cases(param_levels=(), noise_levels=(), push_levels=(), motor_levels=(0.2,),
                  battery_volts=(7.2, 8.4))
    assert [c.label for c in cs] == ["nominal", "motor K_t, K_b -20 %",
                                     "motor K_t, K_b +20 %", "battery 7.2 V", "battery 8.4 V"]
    assert math.isclose(float(cs[3].condition.battery), 0.9, rel_tol=1e-6)
    real = nxtway.default_params()
    p = rb.robot(real, cs[2].condition)
    assert math.isclose(float(p.force_gain), 1.2, rel_tol=1e-6)
    assert float(p.f_m) > float(real.f_m)
    gain = jnp.asarray(lqr.level_gain(real))
    spec = rb.Spec(steps=300, push_interval=300)
    out = jax.jit(jax.vmap(lambda c: rb.evaluate(lqr.act, gain, c, jax.random.key(2), real,
                                                 spec)))(rb.stack([c.condition for c in cs]))
    assert np.all(np.asarray(out.success))
    thd = np.asarray(out.rms_theta_dot)
    assert thd[1] != thd[0] and thd[2] != thd[0]
