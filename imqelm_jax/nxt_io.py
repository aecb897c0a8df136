"""The NXT's raw readings in and its motor duty out: the JAX twin of the exported unit
``controller_nxt.c`` (docs/export.md, "The NXT unit"), operation for operation, float32.

A controller trained on ``nxtway`` sees ``[theta, theta_dot, x, x_dot]`` and returns a
driving force F (N). The robot has none of these: it has the HiTechnic gyro's raw count,
the two motor encoders in degrees, the battery in mV, and motors that take a PWM duty in
-100..100. This module turns the first into the observation and the force into the duty.

**The observation** is the estimate of a steady-state Kalman filter (a state observer) on
the robot's planar linear model (:func:`envs.twip.linear_model`, discretised at ``dt``
with zero-order hold, :func:`imqelm_jax.lqr.model`: ``s[k+1] = A s[k] + B F[k]``),
augmented with the gyro's residual offset ``b`` (rad/s, a slow random walk), so
``z = [theta, theta_dot, x, x_dot, b]``. It measures

* ``y_g = (gyro - offset) * pi / 180 = theta_dot + b + noise``: the gyro's rate after the
  calibration ``offset`` (counts; the HiTechnic gyro gives about one count per deg/s);
* ``y_e = (mean encoder count) * pi / 180 = x / R - theta + noise``: the encoders count the
  wheels relative to the body, from 0 where the program started, so ``x`` is measured
  from ``R theta0`` there (:func:`envs.twip.measure`'s ``x = R (count + theta)``).

Each sample it corrects the prediction with the innovation, ``z += L (y - C z)``
(:func:`step`; the first four entries are the observation), and once the command is known
it predicts the next sample with the force the motors actually get, the integer duty's
stall force at the battery's reading (:func:`command`): ``z[:4] = A z[:4] + B F``, ``b``
unchanged. ``L`` is the steady-state (a-priori covariance) gain of that model, designed
host side in float64 (:func:`design_observer`): measurement noise from the sensors' stated
noise and their one-count quantisation (variance ``q^2 / 12``), process noise a force
disturbance (``q_force B B'``, covering the linearisation and the motor constants'
errors) and the offset's random walk (``q_bias``). A window-differenced wheel speed plus
the current gyro rate (the training env's reading) lags 20 ms and mixes a 40 ms mean with
a current value: with the LQR's 59 N/(m/s) that loop oscillates at the Nyquist rate; the
model-based estimate has neither the lag nor the 1-degree steps' chatter.

**The duty**: the force's voltage ``v = F R R_m / (2 n K_t)`` (:func:`envs.twip.
realistic_params`: the model's action is the stall force of that voltage), as a percentage
of the battery, ``100 v / V_battery``, saturated to +-100 and rounded half away from zero.
Both motors get the same duty: the learned controller is planar.

Everything is pure and jit-able (``init``, ``step``, ``command``, ``duty``, ``round_duty``);
the C unit (:mod:`imqelm_jax.export_nxt`) writes the same operations in the same order, so
its observation and duty equal these to the bit (the tests check it).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

_F32 = jnp.float32
_I32 = jnp.int32

#: radians per degree, float32 (the C unit's imqelm_nxt_deg2rad)
DEG2RAD = float(_F32(math.pi / 180.0))
#: the saturation of the duty, the NXT motor API's range
DUTY_MAX = 100
#: the raw readings' resolution: one count is 1 deg/s (gyro) or 1 degree (encoder), rad
COUNT = math.radians(1.0)
#: process noise: the variance of a force disturbance per step, N^2 (a 1 N error: the
#: linearisation at 0.15 rad, the motors' +-20 % on forces of a few newtons)
Q_FORCE = 1.0
#: process noise: the gyro offset's random walk per step, (rad/s)^2 (a drift of about
#: 1 count/s moves it 1.7e-4 rad/s a step)
Q_BIAS = 3e-8
#: the estimate's length: theta, theta_dot, x, x_dot, gyro offset
NZ = 5


class NXTParams(NamedTuple):
    """The unit's constants (floats float32 in use; tuples so that the params hash)."""

    R: float  # wheel radius, m
    volt_per_newton: float  # R R_m / (2 n K_t): the voltage of a stall force, V/N
    A: tuple  # (4, 4) the discrete model's state matrix
    B: tuple  # (4,) its input column, per newton
    L: tuple  # (5, 2) the observer's gain on the gyro's and the encoders' innovation
    dt: float = 0.01  # the sample time the model is discretised at, s


class NXTState(NamedTuple):
    """The unit's state, what the C struct ``imqelm_nxt_state`` holds."""

    z: jax.Array  # (5,) float32: the prediction of this sample before :func:`step`, its
    #               correction after it; the prediction of the next after :func:`command`
    gyro_offset: jax.Array  # the gyro's calibrated offset, counts (float32)


class NXTRaw(NamedTuple):
    """One step's raw readings (int32 scalars)."""

    gyro: jax.Array  # HiTechnic gyro ADC count
    enc_l: jax.Array  # left motor encoder, degrees
    enc_r: jax.Array  # right motor encoder, degrees


def robot_params(env: dict):
    """The :class:`envs.twip.TWIPParams` of an exported ``env`` (``controller.json``)."""
    from envs import twip

    static = {"substeps", "sensors"}
    names = set(twip.TWIPParams.__dataclass_fields__)
    return twip.TWIPParams(**{k: (int(v) if k in static else float(v))
                              for k, v in env.items() if k in names})


def design_observer(env: dict, q_force: float = Q_FORCE, q_bias: float = Q_BIAS):
    """The observer of the robot ``env``: ``(A, B, L)`` float64, the discrete planar model
    (:func:`imqelm_jax.lqr.model`) and the steady-state Kalman gain ``L`` (5, 2) of its
    augmentation by the gyro offset (the module docstring). ``L = P C' (C P C' + V)^-1``
    with ``P`` the a-priori covariance, the stabilising solution of the discrete algebraic
    Riccati equation ``P = A P A' - A P C' (C P C' + V)^-1 C P A' + W`` (SciPy's
    ``solve_discrete_are`` on the dual pair); ``V = diag(gyro_noise^2 + q^2 / 12, q^2 / 12)``
    with ``q`` one count, ``W = q_force B B' + q_bias e_b e_b'``."""
    import scipy.linalg

    from imqelm_jax import lqr

    p = robot_params(env)
    Ad, Bd = lqr.model(p)
    A = np.eye(NZ)
    A[:4, :4] = Ad
    B = np.zeros((NZ, 1))
    B[:4] = Bd
    C = np.array([[0.0, 1.0, 0.0, 0.0, 1.0], [-1.0, 0.0, 1.0 / float(p.R), 0.0, 0.0]])
    quant = COUNT ** 2 / 12
    V = np.diag([float(p.gyro_noise) ** 2 + quant, quant])
    W = q_force * (B @ B.T)
    W[4, 4] += q_bias
    P = scipy.linalg.solve_discrete_are(A.T, C.T, W, V)
    L = P @ C.T @ np.linalg.inv(C @ P @ C.T + V)
    return Ad, Bd[:, 0], L


def params_from_env(env: dict, motor: dict | None = None, q_force: float = Q_FORCE,
                    q_bias: float = Q_BIAS) -> NXTParams:
    """The unit's constants for a robot of the exported ``env`` (``controller.json``):
    ``R``, ``n`` from it, the motor's ``R_m``, ``K_t`` from ``motor`` (default
    :func:`envs.twip.motor_constants`), the observer of :func:`design_observer`."""
    if motor is None:
        from envs import twip

        motor = twip.motor_constants()
    A, B, L = design_observer(env, q_force, q_bias)
    vpn = float(env["R"]) * motor["R_m"] / (2 * float(env.get("n", 1.0)) * motor["K_t"])

    def t(a):
        return tuple(t(r) for r in a) if np.ndim(a) else float(np.float32(a))

    return NXTParams(R=float(env["R"]), volt_per_newton=vpn, A=t(A), B=t(B), L=t(L),
                     dt=float(env["dt"]))


def newton_per_duty_mv(params: NXTParams) -> float:
    """The stall force of duty 1 at 1 mV, ``1 / (100000 volt_per_newton)`` (N), float32:
    the inverse of :func:`duty`."""
    return float(np.float32(1.0 / (100000.0 * params.volt_per_newton)))


def init(params: NXTParams, theta0=0.0, gyro_offset=600.0) -> NXTState:
    """The state before the first step: tilt ``theta0`` (rad), at rest, ``x = R theta0``
    (the encoders read 0), no residual gyro offset; the gyro's calibrated offset
    ``gyro_offset`` (counts, the mean reading held still)."""
    f = _F32
    theta0 = jnp.asarray(theta0, f)
    z = jnp.stack([theta0, f(0.0), f(params.R) * theta0, f(0.0), f(0.0)])
    return NXTState(z=z, gyro_offset=jnp.asarray(gyro_offset, f))


def step(state: NXTState, raw: NXTRaw, params: NXTParams):
    """One sample, the correction: the new state and ``obs = [theta, theta_dot, x, x_dot]``
    (float32). ``e = y - C z``, ``z_i += L_i0 e_g + L_i1 e_e``."""
    f = _F32
    deg2rad, inv_r = f(DEG2RAD), f(1.0 / params.R)
    z = [state.z[i] for i in range(NZ)]
    y_g = (jnp.asarray(raw.gyro, _I32).astype(f) - state.gyro_offset) * deg2rad
    csum = jnp.asarray(raw.enc_l, _I32) + jnp.asarray(raw.enc_r, _I32)
    y_e = (f(0.5) * csum.astype(f)) * deg2rad
    e_g = y_g - (z[1] + z[4])
    e_e = y_e - (z[2] * inv_r - z[0])
    L = params.L
    z = [z[i] + (f(L[i][0]) * e_g + f(L[i][1]) * e_e) for i in range(NZ)]
    return NXTState(z=jnp.stack(z), gyro_offset=state.gyro_offset), jnp.stack(z[:4])


def command(state: NXTState, duty_cmd, battery_mv, params: NXTParams) -> NXTState:
    """The prediction of the next sample from the corrected state and the command sent:
    ``F = duty * mV / (100000 volt_per_newton)`` (the integer duty's stall force, so the
    saturation and the rounding are in it), ``z[:4] = A z[:4] + B F``."""
    f = _F32
    mv = jnp.maximum(jnp.asarray(battery_mv, _I32), 1).astype(f)
    force = (jnp.asarray(duty_cmd, _I32).astype(f) * mv) * f(newton_per_duty_mv(params))
    z = [state.z[i] for i in range(NZ)]
    A, B = params.A, params.B
    new = []
    for i in range(4):
        acc = f(A[i][0]) * z[0]
        for j in range(1, 4):
            acc = acc + f(A[i][j]) * z[j]
        new.append(acc + f(B[i]) * force)
    return NXTState(z=jnp.stack([*new, z[4]]), gyro_offset=state.gyro_offset)


def duty(force, battery_mv, params: NXTParams) -> jax.Array:
    """The PWM duty of force ``force`` (N) from a battery of ``battery_mv``, saturated to
    +-100, before rounding (float32): ``100 v / V_battery`` computed as
    ``(100000 v) / mV`` (one rounding fewer than volts); a reading below 1 mV counts as 1,
    a non-finite force as 0."""
    f = _F32
    v = jnp.asarray(force, f) * f(params.volt_per_newton)
    mv = jnp.maximum(jnp.asarray(battery_mv, _I32), 1).astype(f)
    d = (f(100000.0) * v) / mv
    d = jnp.where(jnp.isnan(d), f(0.0), d)
    return jnp.clip(d, f(-DUTY_MAX), f(DUTY_MAX))


def round_duty(d) -> jax.Array:
    """``d`` (|d| <= 100) rounded half away from zero, int32. (``jnp.round`` rounds half to
    even; the C unit's ``(int32_t)`` cast truncates toward zero, as the convert here.)"""
    d = jnp.asarray(d, _F32)
    i = d.astype(_I32)
    frac = d - i.astype(_F32)
    return (i + (frac >= 0.5).astype(_I32) - (frac <= -0.5).astype(_I32)).astype(_I32)
