"""The NXT's raw readings of the simulated robot, and its motors driven by PWM duty: what
the exported NXT unit (``controller_nxt.c``, docs/export.md) reads and commands, made
from :mod:`envs.twip`'s physical state.

* **Gyro** (HiTechnic NXT gyro on a sensor port): a 10-bit ADC count, about one count per
  deg/s about an offset near 600 at rest; ``offset + deg(theta_dot) + noise``, the offset
  drifting at ``gyro_drift`` counts/s, rounded to an integer and clipped to the ADC's
  0..1023. The noise is the training env's ``gyro_noise`` (rad/s, converted to counts).
* **Motor encoders**: each wheel's angle relative to the body in whole degrees, zero where
  the program started (the NXT resets its counts then); ``x / R - theta`` for the planar
  part, ``-+ f phi / R`` for the left and right wheel.
* **Battery**: millivolts, as the NXT firmware reports it, constant here (no sag).
* **Drive**: a duty ``d`` in -100..100 puts ``v = d / 100 * V_battery`` on the motor, whose
  stall force is ``F = 2 n K_t v / (R_m R)`` (:func:`envs.twip.realistic_params`; the
  back-EMF is the model's ``f_m``), the inverse of the unit's force-to-duty conversion.

Pure, unbatched, float32/int32 and jit-able, like :mod:`envs.twip`.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs import twip

_F32 = jnp.float32

#: the HiTechnic gyro's offset near 600 counts at rest (each sensor has its own)
GYRO_OFFSET = 600.0
#: its ADC's range, counts
GYRO_MIN, GYRO_MAX = 0, 1023


class SensorModel(NamedTuple):
    """The simulated NXT's sensors beyond :class:`envs.twip.TWIPParams`' noise level.

    ``wheel0`` is the wheels' angle relative to the body where the encoders read 0 (the
    start), rad: ``x0 / R - theta0`` of the initial state."""

    gyro_offset: float = GYRO_OFFSET  # the gyro's true offset at t = 0, counts
    gyro_drift: float = 0.0  # its drift, counts/s
    battery_mv: int = 8000  # the battery's reading, mV (the model's v_max = 8 V)
    wheel0: float = 0.0  # encoder zero, rad


class RawReading(NamedTuple):
    """One sample of the NXT's sensors, int32 each."""

    gyro: jax.Array  # gyro ADC count
    enc_l: jax.Array  # left motor encoder, degrees
    enc_r: jax.Array  # right motor encoder, degrees
    battery_mv: jax.Array  # battery, mV


def sensor_model(y0, params: twip.TWIPParams, **fields) -> SensorModel:
    """A :class:`SensorModel` whose encoders read 0 at the flat state ``y0``."""
    wheel0 = jnp.asarray(y0[2], _F32) / params.R - jnp.asarray(y0[0], _F32)
    return SensorModel(wheel0=wheel0, **fields)


def raw_readings(key: jax.Array, y: jax.Array, t_s, model: SensorModel,
                 params: twip.TWIPParams) -> RawReading:
    """The raw readings of the flat state ``y`` at time ``t_s`` (s) since the start;
    ``key`` draws the gyro's noise."""
    p = params
    y = jnp.asarray(y, _F32)
    deg = _F32(180.0 / math.pi)
    noise = jax.random.normal(key, (), _F32) * (p.gyro_noise * deg)
    gyro = model.gyro_offset + model.gyro_drift * t_s + y[1] * deg + noise
    gyro = jnp.clip(jnp.round(gyro), GYRO_MIN, GYRO_MAX).astype(jnp.int32)
    mean = y[2] / p.R - y[0] - model.wheel0  # wheels relative to the body, from the start
    turn = p.f * y[4] / p.R
    enc_l = jnp.round((mean - turn) * deg).astype(jnp.int32)
    enc_r = jnp.round((mean + turn) * deg).astype(jnp.int32)
    return RawReading(gyro, enc_l, enc_r, jnp.asarray(model.battery_mv, jnp.int32))


def drive_force(duty, battery_mv, params: twip.TWIPParams) -> jax.Array:
    """The driving force (N) of both motors at PWM ``duty`` (-100..100) from a battery of
    ``battery_mv``: the stall force of ``v = duty / 100 * V_battery``."""
    m = twip.motor_constants()
    v = jnp.asarray(duty, _F32) / 100 * (jnp.asarray(battery_mv, _F32) / 1000)
    return (2 * params.n * m["K_t"] * v / (m["R_m"] * params.R)).astype(_F32)


def calibrate_gyro(key: jax.Array, model: SensorModel, params: twip.TWIPParams,
                   samples: int = 100) -> jax.Array:
    """The gyro offset a robot held still measures before it starts: the mean of
    ``samples`` raw readings at rest (counts, float32)."""
    rest = jnp.zeros(6, _F32)
    keys = jax.random.split(key, samples)
    reads = jax.vmap(lambda k: raw_readings(k, rest, 0.0, model, params).gyro)(keys)
    return jnp.mean(reads.astype(_F32))
