"""The NXT's raw readings in and its motor duty out: the JAX twin of the exported unit
``controller_nxt.c`` (docs/export.md, "The NXT unit"), operation for operation, float32.

A controller trained on ``nxtway`` sees ``[theta, theta_dot, x, x_dot]`` and returns a
driving force F (N). The robot has none of these: it has the HiTechnic gyro's raw count,
the two motor encoders in degrees, the battery in mV, and motors that take a PWM duty in
-100..100. This module turns the first into the observation and the force into the duty:

* **tilt rate**: ``theta_dot = (gyro - offset) * pi / 180`` (the gyro gives about one count
  per deg/s);
* **tilt**: ``theta += theta_dot * dt``, from a given initial tilt (0 for a robot started
  upright). The NXT has no sensor of the tilt itself; the NXTway-GS integrates its gyro;
* **gyro offset**: starts at a calibration value (the robot held still) and follows the
  raw count through a first-order low-pass of time constant ``1 / gyro_lp_rate`` (s), as
  the NXTway-GS tracks its gyro's drift: while the robot balances, the mean rate is 0, so
  the low-passed raw count is the offset. The low-pass also bounds the tilt estimate's
  random walk (the integrated gyro noise) at the cost of forgetting a tilt held for many
  time constants. Alone it would pull the estimate back to the initial tilt (the sum of
  ``gyro - offset`` it lets through is the offset's change over ``gyro_lp_rate``), so the
  initial tilt is taken out at the same rate (``theta_init``): the estimate is then the
  true tilt minus its low-pass, which forgets toward upright, where the robot balances;
* **wheel travel** ``x = R (mean encoder angle + theta)`` and **wheel speed**
  ``x_dot = R (encoder rate + theta_dot)``, as :func:`envs.twip.measure` defines them: the
  encoders count the wheels relative to the body. The encoder rate is the count's change
  over the last ``window`` steps (the training env's 40 ms averaging window), divided by
  ``window * dt``; shorter while the window fills, 0 at the first step;
* **duty**: the force's voltage ``v = F R R_m / (2 n K_t)`` (:func:`envs.twip.
  realistic_params`: the model's action is the stall force of that voltage), as a
  percentage of the battery, ``100 v / V_battery``, saturated to +-100 and rounded half
  away from zero. Both motors get the same duty: the learned controller is planar.

Everything is pure and jit-able (``init``, ``step``, ``duty``, ``round_duty``); the C unit
(:mod:`imqelm_jax.export_nxt`) writes the same operations in the same order, so its
observation and duty equal these to the bit (the tests check it over 15000 steps).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

_F32 = jnp.float32
_I32 = jnp.int32

#: radians per degree, float32 (the C unit's IMQELM_NXT_DEG2RAD)
DEG2RAD = float(_F32(math.pi / 180.0))
#: the offset low-pass's rate 1/tau (1/s): tau = 4 s, long against a fall (a second)
#: and short enough that the integrated gyro noise stays near a milliradian
GYRO_LP_RATE = 0.25
#: the saturation of the duty, the NXT motor API's range
DUTY_MAX = 100


class NXTParams(NamedTuple):
    """The unit's constants (float fields float32 in use)."""

    R: float  # wheel radius, m
    volt_per_newton: float  # R R_m / (2 n K_t): the voltage of a stall force, V/N
    window: int  # encoder-rate window, steps
    gyro_lp_rate: float = GYRO_LP_RATE  # 1 / the offset low-pass's time constant, 1/s


class NXTState(NamedTuple):
    """The unit's state, what the C struct ``imqelm_nxt_state`` holds."""

    theta: jax.Array  # tilt estimate, rad (float32)
    theta_init: jax.Array  # the initial tilt's share the offset low-pass has not absorbed
    gyro_offset: jax.Array  # gyro offset estimate, counts (float32)
    enc_sum: jax.Array  # left + right encoder counts of the last ``window`` steps (int32)
    head: jax.Array  # the ring's next slot (int32)
    filled: jax.Array  # entries of the ring in use, up to ``window`` (int32)


class NXTRaw(NamedTuple):
    """One step's raw readings (int32 scalars)."""

    gyro: jax.Array  # HiTechnic gyro ADC count
    enc_l: jax.Array  # left motor encoder, degrees
    enc_r: jax.Array  # right motor encoder, degrees


def params_from_env(env: dict, motor: dict | None = None) -> NXTParams:
    """The unit's constants for a robot of the exported ``env`` (``controller.json``):
    ``R``, ``n`` from it, the motor's ``R_m``, ``K_t`` from ``motor`` (default
    :func:`envs.twip.motor_constants`), the window from its wheel-speed resolution
    (``encoder_res / speed_res``, 40 ms on ``nxtway``; 40 ms where it has none)."""
    if motor is None:
        from envs import twip

        motor = twip.motor_constants()
    dt = float(env["dt"])
    enc, speed = float(env.get("encoder_res", 0.0)), float(env.get("speed_res", 0.0))
    seconds = enc / speed if enc > 0 and speed > 0 else 0.04
    window = max(1, round(seconds / dt))
    vpn = float(env["R"]) * motor["R_m"] / (2 * float(env.get("n", 1.0)) * motor["K_t"])
    return NXTParams(R=float(env["R"]), volt_per_newton=vpn, window=int(window))


def init(params: NXTParams, theta0=0.0, gyro_offset=600.0) -> NXTState:
    """The state before the first step: tilt ``theta0`` (rad), gyro offset ``gyro_offset``
    (counts, the calibration), an empty encoder window."""
    return NXTState(theta=jnp.asarray(theta0, _F32), theta_init=jnp.asarray(theta0, _F32),
                    gyro_offset=jnp.asarray(gyro_offset, _F32),
                    enc_sum=jnp.zeros(params.window, _I32), head=jnp.zeros((), _I32),
                    filled=jnp.zeros((), _I32))


def step(state: NXTState, raw: NXTRaw, dt, params: NXTParams):
    """One sample: the new state and ``obs = [theta, theta_dot, x, x_dot]`` (float32)."""
    f = _F32
    deg2rad, dt = f(DEG2RAD), jnp.asarray(dt, f)
    g = jnp.asarray(raw.gyro, _I32).astype(f)
    rate_counts = g - state.gyro_offset
    theta_dot = rate_counts * deg2rad
    a = dt * f(params.gyro_lp_rate)
    theta = (state.theta + theta_dot * dt) - a * state.theta_init
    theta_init = state.theta_init - a * state.theta_init
    offset = state.gyro_offset + a * rate_counts

    w = params.window
    csum = jnp.asarray(raw.enc_l, _I32) + jnp.asarray(raw.enc_r, _I32)
    n = jnp.minimum(state.filled, w)
    old = state.enc_sum[(state.head + w - n) % w]
    moved = (f(0.5) * (csum - old).astype(f)) * deg2rad
    span = jnp.maximum(n, 1).astype(f) * dt
    wheel_rate = jnp.where(n > 0, moved / span, f(0.0))
    wheel = (f(0.5) * csum.astype(f)) * deg2rad
    R = f(params.R)
    obs = jnp.stack([theta, theta_dot, R * (wheel + theta), R * (wheel_rate + theta_dot)])
    new = NXTState(theta=theta, theta_init=theta_init, gyro_offset=offset,
                   enc_sum=state.enc_sum.at[state.head].set(csum),
                   head=(state.head + 1) % w, filled=jnp.minimum(state.filled + 1, w))
    return new, obs.astype(f)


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
