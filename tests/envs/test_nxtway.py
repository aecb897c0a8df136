"""The realistic robot (envs/nxtway.py, ``envs.twip.realistic_params``): the voltage-driven
motor, the sensors, the wide reset."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

import envs
from envs import nxtway, twip

P = twip.default_params()
REAL = nxtway.default_params()
IDEAL_REAL = REAL.replace(sensors=0)  # the realistic motor with ideal sensors
R_M, K_T, K_B, V_MAX = 6.69, 0.317, 0.468, 8.0

finite = st.floats(-1.0, 1.0, allow_nan=False, width=32)
state6 = st.tuples(*(finite for _ in range(6))).map(lambda v: np.array(v, np.float32))


def voltage_dynamics(y, v_l, v_r, p):
    """Reference: the NXTway-GS motor equation written out, tau = (n K_t / R_m)(v - n K_b w)
    per wheel, w its rate relative to the body, on the torque-driven robot ``p``."""
    th_d, x_d, ph_d = y[1], y[3], y[5]
    w_l = (x_d - p.f * ph_d) / p.R - th_d
    w_r = (x_d + p.f * ph_d) / p.R - th_d
    tau_l = p.n * K_T / R_M * (v_l - p.n * K_B * w_l)
    tau_r = p.n * K_T / R_M * (v_r - p.n * K_B * w_r)
    return twip.dynamics(y, jnp.stack([tau_l, tau_r]), p)


@settings(max_examples=25, deadline=None)
@given(state6, finite, finite)
def test_back_emf_is_the_voltage_driven_motor(y, a, b):
    """The realistic robot's torque-source-plus-damping form equals the motor equation."""
    v_l, v_r = V_MAX * a, V_MAX * b
    ref = voltage_dynamics(jnp.asarray(y), v_l, v_r, P)
    # the driver's conversion: the voltage v gives the stall torque n K_t v / R_m
    tau = jnp.asarray([P.n * K_T * v_l / R_M, P.n * K_T * v_r / R_M], jnp.float32)
    got = twip.dynamics(jnp.asarray(y), tau, IDEAL_REAL)
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=2e-4, atol=2e-4)


def test_force_limit_is_the_battery_stall_force():
    assert math.isclose(REAL.max_force, 2 * K_T * V_MAX / (R_M * P.R), rel_tol=1e-6)
    assert math.isclose(REAL.f_m - P.f_m, K_T * K_B / R_M, rel_tol=1e-6)
    # top speed at full voltage, no load: the back-EMF cancels the voltage near v / K_b
    s = twip.from_vector(jnp.zeros(6), 0)
    for _ in range(300):  # 3 s on the floor, body held upright
        _, s, *_ = twip.step(None, s, REAL.max_force, IDEAL_REAL.replace(theta_threshold=3.2))
        s = s.replace(theta=jnp.zeros(()), theta_dot=jnp.zeros(()))
    assert abs(float(s.x_dot) / P.R - V_MAX / K_B) < 0.1 * V_MAX / K_B


def test_stiff_damping_needs_the_substeps():
    a, _ = (np.asarray(m, np.float64) for m in twip.linear_model(REAL))
    fastest = np.min(np.real(np.linalg.eigvals(a)))
    assert fastest < -200  # the electrical damping's pole
    h = REAL.dt / REAL.substeps
    assert abs(fastest) * h < 2.78  # inside RK4's real-axis stability interval
    unstable = np.max(np.real(np.linalg.eigvals(a)))
    assert 5.0 < unstable < 11.0  # slower to fall than the torque-driven robot (11 1/s)


def test_sensors_quantise_and_add_noise():
    y = jnp.asarray([0.1, 0.3, 0.2, 0.05, 0.0, 0.0], jnp.float32)
    quiet = REAL.replace(gyro_noise=0.0, theta_noise=0.0)
    obs = np.asarray(twip.measure(jax.random.key(0), y, quiet))
    assert obs[0] == np.float32(0.1)  # tilt estimate without its noise
    deg = math.radians(1.0)
    assert abs(obs[1] / deg - round(obs[1] / deg)) < 1e-4  # whole degrees per second
    assert abs(obs[1] - 0.3) <= deg / 2 + 1e-6
    count = (obs[2] / P.R - obs[0]) / deg
    assert abs(count - round(count)) < 1e-3  # whole encoder degrees
    assert abs(obs[2] - 0.2) <= P.R * deg / 2 + 1e-6
    assert abs(obs[3] - 0.05) <= P.R * (REAL.speed_res + deg) / 2 + 1e-6
    # noise: mean ~ truth, std ~ the set level (quantisation adds res^2 / 12)
    keys = jax.random.split(jax.random.key(1), 4000)
    many = np.asarray(jax.vmap(lambda k: twip.measure(k, y, REAL))(keys))
    assert abs(many[:, 0].mean() - 0.1) < 3 * REAL.theta_noise / math.sqrt(4000) + 1e-6
    assert abs(many[:, 0].std() / REAL.theta_noise - 1) < 0.1
    want = math.sqrt(REAL.gyro_noise**2 + deg**2 / 12)
    assert abs(many[:, 1].std() / want - 1) < 0.15
    # ideal sensors: the observation is the state, whatever the key
    np.testing.assert_allclose(np.asarray(twip.measure(jax.random.key(2), y, REAL.replace(
        gyro_noise=0.0, theta_noise=0.0, gyro_res=0.0, encoder_res=0.0, speed_res=0.0))),
        np.asarray(y[:4]), rtol=1e-6)


def test_step_draws_noise_from_its_key_and_ideal_sensors_ignore_it():
    _, s = twip.reset(jax.random.key(0), REAL)
    o1, s1, *_ = twip.step(jax.random.key(1), s, 1.0, REAL)
    o2, s2, *_ = twip.step(jax.random.key(2), s, 1.0, REAL)
    assert not np.array_equal(np.asarray(o1), np.asarray(o2))  # readings differ
    assert np.array_equal(np.asarray(twip.to_vector(s1)), np.asarray(twip.to_vector(s2)))
    o3, *_ = twip.step(jax.random.key(1), s, 1.0, P)
    o4, *_ = twip.step(jax.random.key(2), s, 1.0, P)
    assert np.array_equal(np.asarray(o3), np.asarray(o4))


def test_reset_is_wide():
    keys = jax.random.split(jax.random.key(0), 2000)
    th = np.asarray(jax.vmap(lambda k: twip.reset(k, REAL)[1].theta)(keys))
    assert np.all(np.abs(th) <= 0.15) and np.abs(th).max() > 0.14
    assert np.mean(np.abs(th) > 0.1) > 0.25  # a third of the starts lean beyond 0.1 rad


def _lqr(p):
    a, b = (np.asarray(m, np.float64) for m in twip.linear_model(p))
    s = scipy.linalg.solve_continuous_are(a, b, np.diag([100.0, 1.0, 10.0, 1.0]), np.eye(1))
    return jnp.asarray(-(b.T @ s)[0], jnp.float32)


def test_lqr_on_the_readings_balances_from_the_wide_reset():
    """The task is feasible as the robot senses it: an LQR fed the sensors' readings."""
    k = _lqr(REAL)

    def run(key):
        obs, s = twip.reset(jax.random.fold_in(key, 0), REAL)

        def body(c, t):
            obs, s, dead = c
            obs, s, _, d, _ = twip.step(jax.random.fold_in(key, t + 1), s, k @ obs, REAL)
            return (obs, s, dead | d), s.theta

        (_, s, dead), th = jax.lax.scan(body, (obs, s, False), jnp.arange(1000))
        return dead, th

    dead, th = jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(3), 64))
    assert not np.any(np.asarray(dead))
    assert np.all(np.abs(np.asarray(th)[:, -100:]) < 0.025)  # settled into the band


def test_registry():
    env = envs.make("nxtway")
    assert env.name == nxtway.NAME == "nxtway" and env.obs_size == 4
    p = env.default_params()
    assert p.sensors == 1 and p.substeps == 2 and p.init_theta == 0.15
    assert "nxtway" in envs.ROBOTS and "twip" in envs.ROBOTS


def test_motor_params_scale_the_force_the_damping_and_the_battery_limit():
    """A motor constant k times nominal, with the driver converting by the nominal one:
    the commanded force gives k times itself, the back-EMF damping k^2 times its own; the
    battery's voltage scales the force limit only."""
    assert math.isclose(REAL.back_emf, K_T * K_B / R_M, rel_tol=1e-6) and P.back_emf == 0.0
    same = twip.motor_params(REAL)
    assert all(float(a) == float(b) for a, b in zip(jax.tree.leaves(same),
                                                    jax.tree.leaves(REAL), strict=True))
    hot = twip.motor_params(REAL, motor=1.2, battery=0.9)
    assert math.isclose(hot.f_m - P.f_m, 1.44 * K_T * K_B / R_M, rel_tol=1e-5)
    f = float(twip.applied_force(1.0, hot))
    assert math.isclose(f, 1.2, rel_tol=1e-6)  # unsaturated: the gain
    limit = float(twip.applied_force(1e3, hot))
    assert math.isclose(limit, 1.2 * 0.9 * REAL.max_force, rel_tol=1e-6)
    assert float(twip.applied_force(-1e3, REAL)) == float(np.float32(-REAL.max_force))
    # the step applies it: the same state after a step with force_gain 2 and F as with F 2F
    s = twip.from_vector(jnp.zeros(6), 0)
    a = twip.step(None, s, 1.0, IDEAL_REAL.replace(force_gain=2.0))[1]
    b = twip.step(None, s, 2.0, IDEAL_REAL)[1]
    np.testing.assert_allclose(np.asarray(twip.to_vector(a)), np.asarray(twip.to_vector(b)),
                               rtol=1e-6)
