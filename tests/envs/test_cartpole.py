"""Tests of the cart-pole (envs/cartpole.py) against the published equations."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from envs import cartpole

P = cartpole.default_params()
step = jax.jit(cartpole.step)


def gymnasium_step(state, force, mu_c=0.0, mu_p=0.0, dtype=np.float64):
    """A NumPy transcription of Gymnasium's CartPoleEnv.step ('euler'), state in Gymnasium's
    order (x, x_dot, theta, theta_dot), with Barto, Sutton & Anderson's (1983) friction terms
    added the way their appendix writes them (both zero in Gymnasium)."""
    gravity, masscart, masspole, length, tau = (dtype(v) for v in (9.8, 1.0, 0.1, 0.5, 0.02))
    total_mass = masspole + masscart
    polemass_length = masspole * length
    x, x_dot, theta, theta_dot = (dtype(v) for v in state)
    force, mu_c, mu_p = dtype(force), dtype(mu_c), dtype(mu_p)
    costheta, sintheta = np.cos(theta), np.sin(theta)
    temp = (force + polemass_length * theta_dot**2 * sintheta - mu_c * np.sign(x_dot)) / total_mass
    thetaacc = (gravity * sintheta - costheta * temp - mu_p * theta_dot / polemass_length) / (
        length * (dtype(4.0) / dtype(3.0) - masspole * costheta**2 / total_mass)
    )
    xacc = temp - polemass_length * thetaacc * costheta / total_mass
    x = x + tau * x_dot
    x_dot = x_dot + tau * xacc
    theta = theta + tau * theta_dot
    theta_dot = theta_dot + tau * thetaacc
    x_threshold, theta_threshold = 2.4, 12 * 2 * math.pi / 360
    terminated = x < -x_threshold or x > x_threshold or theta < -theta_threshold
    terminated = terminated or theta > theta_threshold
    return np.array([x, x_dot, theta, theta_dot], dtype), bool(terminated)


def to_gym(y):  # paper order [theta, theta_dot, x, x_dot] -> Gymnasium's
    return np.asarray(y)[[2, 3, 0, 1]]


def from_gym(g):
    return np.asarray(g)[[2, 3, 0, 1]]


def _run(params, forces, y0):
    def body(s, f):
        obs, s2, r, d, info = cartpole.step(None, s, f, params)
        return s2, (obs, d)

    return jax.lax.scan(body, cartpole.from_vector(y0, 0), forces)[1]


run = jax.jit(_run)


@pytest.mark.parametrize("friction", [False, True])
def test_matches_numpy_transcription_step_for_step(friction):
    params = cartpole.friction_params() if friction else P
    mu = (0.0005, 0.000002) if friction else (0.0, 0.0)
    rng = np.random.default_rng(1 + friction)
    forces = rng.choice([-10.0, 10.0], size=200).astype(np.float32)
    y0 = rng.uniform(-0.05, 0.05, 4).astype(np.float32)
    obs, done = (np.asarray(a) for a in run(params, jnp.asarray(forces), jnp.asarray(y0)))

    # one step at a time from the env's own states (no accumulation of float32 rounding)
    prev = np.concatenate([y0[None], obs[:-1]])
    for i in range(200):
        ref32, _ = gymnasium_step(to_gym(prev[i]), forces[i], *mu, dtype=np.float32)
        ref64, term = gymnasium_step(to_gym(prev[i]), forces[i], *mu)
        np.testing.assert_allclose(from_gym(ref32), obs[i], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(from_gym(ref64), obs[i], rtol=1e-5, atol=1e-5)
        assert term == done[i]
    assert done.any() and not done.all()  # the random sequence really did make it fail

    # and the whole 200-step open-loop float32 rollout against the float32 transcription
    g = to_gym(y0).astype(np.float32)
    for i in range(200):
        g, _ = gymnasium_step(g, forces[i], *mu, dtype=np.float32)
        np.testing.assert_allclose(from_gym(g), obs[i], rtol=1e-3, atol=1e-4)


def test_friction_terms_act_as_published():
    y = jnp.array([0.1, 0.5, 0.0, 1.0])
    plain = np.asarray(cartpole.dynamics(y, 0.0, P))
    fric = np.asarray(cartpole.dynamics(y, 0.0, cartpole.friction_params()))
    assert fric[3] < plain[3]  # the cart, moving toward +x, is slowed
    assert np.all(np.asarray(cartpole.dynamics(jnp.zeros(4), 0.0, cartpole.friction_params())) == 0)


def test_thresholds_and_reward():
    def one(y, force=0.0):
        return step(None, cartpole.from_vector(jnp.asarray(y, jnp.float32), 0), force, P)

    assert abs(P.theta_threshold - math.radians(12)) < 1e-12 and P.x_threshold == 2.4
    _, _, r, done, info = one([0.02, 0, 0, 0])
    assert float(r) == 0.0 and not bool(done)
    _, _, r, done, info = one([0.03, 0, 0, 0])
    assert float(r) == -1.0 and not bool(done)
    _, s, r, done, info = one([0.2095, 0, 0, 0])  # Euler: theta moves with the old theta_dot = 0
    assert float(s.theta) == np.float32(0.2095) and bool(done) and bool(info["fell"])
    _, _, r, done, info = one([0.2094, 0, 0, 0])
    assert not bool(done)
    _, _, r, done, info = one([-0.2095, 0, 0, 0])
    assert bool(done) and bool(info["fell"])
    _, _, r, done, info = one([0.0, 0, 2.401, 0])
    assert bool(done) and bool(info["x_out"]) and not bool(info["fell"])
    _, _, r, done, info = one([0.0, 0, -2.401, 0])
    assert bool(done) and bool(info["x_out"])
    _, _, r, done, info = one([0.0, 0, 2.399, 0])
    assert not bool(done)


def test_action_clipped_and_nonfinite_caught():
    s = cartpole.from_vector(jnp.zeros(4), 3)
    _, a, *_ = step(None, s, 1e6, P)
    _, b, *_ = step(None, s, 10.0, P)
    np.testing.assert_array_equal(
        np.asarray(cartpole.to_vector(a)), np.asarray(cartpole.to_vector(b))
    )
    assert float(b.x_dot) > 0 and float(b.theta_dot) < 0  # push right: pole tips left
    obs, s2, r, done, info = step(None, s, jnp.nan, P)
    assert bool(done) and bool(info["nonfinite"]) and float(r) == -1.0 and int(s2.t) == 4
    np.testing.assert_array_equal(np.asarray(obs), np.zeros(4))
    big = cartpole.from_vector(jnp.array([0.0, 1e30, 0.0, 0.0]), 0)
    _, s2, _, done, info = step(None, big, 0.0, P)
    assert bool(done) and bool(info["nonfinite"])
    np.testing.assert_array_equal(
        np.asarray(cartpole.to_vector(s2)), np.array([0.0, 1e30, 0.0, 0.0], np.float32)
    )


def test_reset_within_documented_ranges():
    keys = jax.random.split(jax.random.key(0), 2000)
    obs, s = jax.jit(jax.vmap(cartpole.reset, in_axes=(0, None)))(keys, P)
    obs = np.asarray(obs)
    assert obs.dtype == np.float32 and obs.shape == (2000, cartpole.obs_size)
    assert np.all(np.abs(obs) <= 0.05) and np.all(np.abs(obs).max(axis=0) > 0.045)
    assert np.all(np.asarray(s.t) == 0)


@settings(max_examples=20, deadline=None)
@given(
    st.tuples(*(st.floats(-0.25, 0.25, width=32) for _ in range(4))), st.floats(-10, 10, width=32)
)
def test_mirror_symmetry(y, f):
    y = jnp.asarray(y, jnp.float32)
    a = np.asarray(cartpole.integrate(y, f, P))
    b = np.asarray(cartpole.integrate(-y, -f, P))
    np.testing.assert_allclose(b, -a, rtol=1e-6, atol=1e-7)


def test_vmaps_over_states_and_params():
    forces = jnp.asarray(np.random.default_rng(0).choice([-10.0, 10.0], 50), jnp.float32)
    y0s = jax.vmap(lambda k: cartpole.reset(k, P)[0])(jax.random.split(jax.random.key(1), 6))
    batched, _ = jax.jit(jax.vmap(_run, in_axes=(None, None, 0)))(P, forces, y0s)
    single, _ = run(P, forces, y0s[4])
    np.testing.assert_allclose(np.asarray(batched[4]), np.asarray(single), rtol=1e-6, atol=1e-7)

    carts = jnp.array([0.5, 1.0, 2.0], jnp.float32)
    params = jax.tree.map(lambda v: jnp.full((3,), v, jnp.float32), P).replace(masscart=carts)
    out, _ = jax.jit(jax.vmap(_run, in_axes=(0, None, None)))(params, forces, y0s[0])
    out = np.asarray(out)
    assert np.abs(out[0] - out[1]).max() > 1e-2 and np.abs(out[1] - out[2]).max() > 1e-2
    np.testing.assert_allclose(out[1], np.asarray(run(P, forces, y0s[0])[0]), rtol=1e-6, atol=1e-7)


def test_fixed_bang_bang_rule_balances_15000_steps():
    # F = +-10 N by the sign of a weighted sum of the four states (classic tau = 0.02 s)
    k = jnp.array([10.0, 2.0, 0.3, 1.0])

    def go(y0):
        def body(carry, _):
            s, done = carry
            f = P.max_force * jnp.sign(k @ cartpole.observe(s))
            _, s2, _, d, _ = cartpole.step(None, s, f, P)
            return (s2, done | d), None

        (s, done), _ = jax.lax.scan(body, (cartpole.from_vector(y0, 0), False), None, length=15000)
        return done, s.t

    y0s = jax.vmap(lambda k: cartpole.reset(k, P)[0])(jax.random.split(jax.random.key(2), 8))
    done, t = jax.jit(jax.vmap(go))(y0s)
    assert not np.any(np.asarray(done)) and np.all(np.asarray(t) == 15000)


def test_registry():
    env = envs.make("cartpole")
    assert env.name == cartpole.NAME == "cartpole" and env.obs_size == 4
    obs, s = env.reset(jax.random.key(0), env.default_params())
    assert obs.shape == (4,) and obs.dtype == jnp.float32
    with pytest.raises(ValueError, match="env"):
        envs.make("CartPole-v1")
