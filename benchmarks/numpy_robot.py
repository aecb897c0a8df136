"""The robot and the protocol loop in NumPy, one run at a time: what the sequential NumPy
learner (``benchmarks.numpy_imqelm``) runs on, transcribed the way a NumPy (or MATLAB) user
would write it -- a Python loop, float64 arrays, no JAX anywhere in this module.

* the robot: ``envs.twip.dynamics`` / ``integrate`` (classic RK4, ``substeps`` per dt),
  ``step`` (force clipped, equal wheel torques ``F R / 2``) and ``envs.base.transition``
  (fall, leave the floor, non-finite state, the paper's reward);
* the protocol (``imqelm_jax.protocol``): trials, resets after a fall, failure counting,
  success after ``success_steps`` steps, abandonment after ``max_failures`` or at
  ``max_steps`` (:func:`run_protocol`, for any agent with ``act``, ``observe``,
  ``on_failure`` and ``levels``).

Random numbers (the per-step uniforms, the reset states) come from a
``numpy.random.Generator``; they do not reproduce JAX's streams.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

# --- NXTway-GS constants, as in envs/twip.py ---------------------------------------------------
_G = 9.81
_M_WHEEL = 0.03
_R_WHEEL = 0.04
_M_BODY = 0.6
_W_BODY = 0.14
_D_BODY = 0.04
_H_BODY = 0.144
_J_MOTOR = 1e-5
_GEAR = 1.0
_F_M = 0.0022
_F_W = 0.0


@dataclass(frozen=True)
class Params:
    """The default ``envs.twip.TWIPParams``, field for field (a test checks they agree)."""

    g: float = _G
    m: float = _M_BODY
    m_w: float = _M_WHEEL
    R: float = _R_WHEEL
    f: float = _W_BODY / 2
    L: float = _H_BODY / 2
    J_theta: float = _M_BODY * (_H_BODY / 2) ** 2 / 3
    J_phi: float = _M_BODY * (_W_BODY**2 + _D_BODY**2) / 12
    J_roll: float = _M_BODY * (_W_BODY**2 + _D_BODY**2) / 12
    J_w: float = _M_WHEEL * _R_WHEEL**2 / 2
    J_wd: float = 0.0
    J_m: float = _J_MOTOR
    n: float = _GEAR
    f_m: float = _F_M
    f_w: float = _F_W
    max_force: float = 2.0
    dt: float = 0.01
    theta_threshold: float = math.radians(12.0)
    x_threshold: float = 2.4
    reward_band: float = 0.025
    init_theta: float = 0.05
    init_theta_dot: float = 0.05
    init_x: float = 0.05
    init_x_dot: float = 0.05
    init_phi: float = 0.0
    init_phi_dot: float = 0.0
    substeps: int = 1
    # the robot's sensors (envs.twip.measure): this reference has the ideal ones only
    # (sensors = 0, the twip default), so the readings below stay unused here
    sensors: int = 0
    gyro_noise: float = 0.0
    gyro_offset: float = 0.0
    gyro_res: float = 0.0
    theta_noise: float = 0.0
    theta_offset: float = 0.0
    encoder_res: float = 0.0
    speed_res: float = 0.0
    # the motors as the driver sees them (envs.twip.applied_force; robustness conditions)
    force_gain: float = 1.0
    supply: float = 1.0
    back_emf: float = 0.0


# ------------------------------------------------------------------------------ the robot


def dynamics(y: np.ndarray, u: np.ndarray, p: Params) -> np.ndarray:
    """dy/dt for ``y = [theta, theta_dot, x, x_dot, phi, phi_dot]``, ``u = [M_l, M_r]``."""
    th, thd, xd, phd = y[0], y[1], y[3], y[5]
    tau_l, tau_r = u[0], u[1]
    if not math.isfinite(th):  # a blown-up state stays non-finite (math.cos would raise)
        return np.full(6, np.nan)
    c, s = math.cos(th), math.sin(th)
    jm = p.n**2 * p.J_m
    m_xx = p.m + 2 * p.m_w + 2 * (p.J_w + jm) / p.R**2
    m_xt = p.m * p.L * c - 2 * jm / p.R
    m_tt = p.m * p.L**2 + p.J_theta + 2 * jm
    i_phi = (2 * p.m_w * p.f**2 + 2 * (p.J_w + jm) * p.f**2 / p.R**2 + 2 * p.J_wd
             + p.J_phi * c**2 + (p.J_roll + p.m * p.L**2) * s**2)
    di_phi = 2 * (p.J_roll + p.m * p.L**2 - p.J_phi) * s * c

    slip = xd / p.R - thd
    q_x = (tau_l + tau_r) / p.R - (2 / p.R) * (p.f_m * slip + p.f_w * xd / p.R)
    q_th = -(tau_l + tau_r) + 2 * p.f_m * slip
    q_ph = (p.f / p.R) * (tau_r - tau_l) - 2 * (p.f_m + p.f_w) * p.f**2 / p.R**2 * phd

    rhs_x = q_x + p.m * p.L * s * thd**2
    rhs_th = q_th + p.m * p.g * p.L * s + 0.5 * di_phi * phd**2
    det = m_xx * m_tt - m_xt**2
    xdd = (m_tt * rhs_x - m_xt * rhs_th) / det
    thdd = (m_xx * rhs_th - m_xt * rhs_x) / det
    phdd = (q_ph - di_phi * thd * phd) / i_phi
    return np.array([thd, thdd, xd, xdd, phd, phdd])


def integrate(y: np.ndarray, u: np.ndarray, p: Params) -> np.ndarray:
    """One sampling step ``p.dt``: classic RK4 with ``p.substeps`` sub-steps, u held."""
    h = p.dt / p.substeps
    for _ in range(p.substeps):
        k1 = dynamics(y, u, p)
        k2 = dynamics(y + 0.5 * h * k1, u, p)
        k3 = dynamics(y + 0.5 * h * k2, u, p)
        k4 = dynamics(y + h * k3, u, p)
        y = y + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def env_step(y: np.ndarray, force: float, p: Params):
    """Applies the driving force (clipped) for one dt. Returns ``(y, r_ex, done, nonfinite)``;
    a non-finite result keeps the previous state and ends the trial (as envs/base.py)."""
    limit = p.max_force * p.supply  # envs.twip.applied_force
    force = min(max(force, -limit), limit) * p.force_gain
    tau = force * p.R / 2
    with np.errstate(over="ignore", invalid="ignore"):  # a blow-up is handled below
        y1 = integrate(y, np.array([tau, tau]), p)
    nonfinite = not np.all(np.isfinite(y1))
    if nonfinite:
        y1 = y
    fell = abs(y1[0]) > p.theta_threshold
    x_out = abs(y1[2]) > p.x_threshold
    in_band = abs(y1[0]) < p.reward_band and not nonfinite
    return y1, (0.0 if in_band else -1.0), bool(fell or x_out or nonfinite), nonfinite


def reset_state(rng: np.random.Generator, p: Params) -> np.ndarray:
    """Initial state uniform in ``[-w, w]`` per component (the ``init_*`` half-widths)."""
    half = np.array([p.init_theta, p.init_theta_dot, p.init_x, p.init_x_dot,
                     p.init_phi, p.init_phi_dot])
    return rng.uniform(-1.0, 1.0, 6) * half


# ------------------------------------------------------------------------------ the ELMs


def activate(z: np.ndarray, activation: str) -> np.ndarray:
    if activation == "bipolar_sigmoid":
        return np.tanh(0.5 * z)  # (1 - e^-z) / (1 + e^-z)
    if activation == "tanh":
        return np.tanh(z)
    if activation == "sigmoid":
        return 1.0 / (1.0 + np.exp(-z))
    if activation == "relu":
        return np.maximum(z, 0.0)
    raise ValueError(f"unknown activation {activation!r}")


def fallen_value(gamma: float) -> float:
    """As ``motivation.fallen_value``: a fallen robot's evaluation, ``-1 / (1 - gamma)``."""
    return -1.0 / (1.0 - gamma) if gamma < 1.0 else -1e6


# ------------------------------------------------------------------------------ the protocol


def run_protocol(agent, n_steps: int, proto, params: Params, rng: np.random.Generator,
                 record: bool = False) -> dict:
    """One run of the protocol for ``n_steps`` steps (continuing across trials), or until
    it is done (success, ``max_failures`` or ``max_steps``), whichever comes first.

    ``agent.act(obs, u)`` is the index of the force level (``agent.levels``, times
    ``max_force``) taken at observation ``obs`` with the step's uniform ``u``;
    ``agent.observe(obs, action, r_ex, next_obs, fell)`` learns from the transition and
    ``agent.on_failure()`` is called after each fall. Draws the initial state, then per step
    the uniform, and after a fall the next initial state, all from ``rng``. Returns
    ``steps, failures, trial_lengths, wall_s`` (the loop's time), ``success``, ``done``
    and ``nonfinite``; with ``record`` also ``obs`` (steps, 4) and ``action`` (steps,)."""
    y = reset_state(rng, params)
    t = trial_t = failures = nonfinite_falls = 0
    trial_lengths: list[int] = []
    success = done = False
    obs_log, act_log = [], []

    t0 = time.perf_counter()
    while t < n_steps and not done:
        obs = y[:4].copy()
        idx = agent.act(obs, rng.random())
        y_next, r_ex, fell, nonfinite = env_step(y, agent.levels[idx] * params.max_force,
                                                 params)
        agent.observe(obs, idx, r_ex, y_next[:4], fell)
        if record:
            obs_log.append(obs)
            act_log.append(idx)
        t += 1
        trial_t += 1
        success = (not fell) and trial_t >= proto.success_steps
        if fell:
            failures += 1
            nonfinite_falls += int(nonfinite)
            trial_lengths.append(trial_t)
            agent.on_failure()
            y = reset_state(rng, params)
            trial_t = 0
        else:
            if success:
                trial_lengths.append(trial_t)
            y = y_next
        done = success or failures > proto.max_failures or t >= proto.max_steps
    wall_s = time.perf_counter() - t0

    out = {
        "steps": t,
        "failures": failures,
        "trial_lengths": np.asarray(trial_lengths[: proto.max_failures + 1], np.int64),
        "wall_s": wall_s,
        "success": success,
        "done": done,
        "nonfinite": nonfinite_falls,
    }
    if record:
        out["obs"] = np.asarray(obs_log).reshape(-1, 4)
        out["action"] = np.asarray(act_log, np.int64)
    return out
