"""A standalone NumPy evaluator for an exported IM-Q-ELM controller (``docs/export.md``):
either kind, the closed-form learner's ELMs (``kind = "q_elm"``, :class:`Controller`) or the
actor-critic reading's nets (``kind = "actor_critic"``, :class:`ActorCriticController`).

Depends on NumPy and the standard library only: it imports no JAX (and nothing else of this
project), so it can be copied next to a ``controller.json`` / ``controller.npz`` and used
on a machine without JAX::

    from imqelm_jax import numpy_controller as nc
    ctl = nc.load("export/controller.json")
    force_newtons = ctl.force([theta, theta_dot, x, x_dot])
    trial = nc.run_trial(ctl, max_steps=1500)      # the exported robot, simulated in NumPy

It also holds a NumPy transcription of ``envs/twip.py`` (the TWIP dynamics with classic
RK4, float32 like the JAX model) so that an exported controller can be tried on the robot it
was trained for.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "imqelm-controller"
# 2 added the required field "kind" (and kind "actor_critic"); 3 the field
# "actor_obs_scale" (kind q_elm), which a version-2 reader would ignore and so misread
FORMAT_VERSION = 3
#: the versions this reader loads; a version-1 file has no "kind" and is a "q_elm" one;
#: version 1 and 2 files have no "actor_obs_scale" (the action ELM divides by obs_scale)
SUPPORTED_VERSIONS = (1, 2, 3)
KINDS = ("q_elm", "actor_critic")
#: the policies of kind q_elm this reader computes
POLICIES = ("actor_nearest",)
#: and those it refuses, with why: no learner of this release writes them
RETIRED_POLICIES = {
    "q_greedy": "policy 'q_greedy' was written by the discrete-action Q reading, retired in "
                "0.2.0; load it with a 0.1.x release",
}
OBS_NAMES = ("theta", "theta_dot", "x", "x_dot")
OBS_UNITS = ("rad", "rad/s", "m", "m/s")
_F32 = np.float32


class FormatError(ValueError):
    """The file is not a readable controller of a supported format version."""


def activate(z: np.ndarray, activation: str) -> np.ndarray:
    """The hidden activation g (the same four as ``imqelm_jax.elm.activate``)."""
    if activation == "bipolar_sigmoid":
        return np.tanh(_F32(0.5) * z)
    if activation == "tanh":
        return np.tanh(z)
    if activation == "sigmoid":
        return (_F32(1) / (_F32(1) + np.exp(-z))).astype(z.dtype)
    if activation == "relu":
        return np.maximum(z, _F32(0))
    raise FormatError(f"unknown activation {activation!r}")


def features(w: np.ndarray, b: np.ndarray, x: np.ndarray, activation: str) -> np.ndarray:
    """``[g(x W + b), 1]``: hidden features with the bias feature appended, shape (n + 1,)."""
    z = np.sum(x[:, None] * w, axis=0) + b
    return np.concatenate([activate(z, activation), np.ones(1, z.dtype)])


@dataclass(frozen=True)
class Controller:
    """A loaded controller: ``force(obs)`` is the exported policy in newtons."""

    policy: str  # "actor_nearest": the action ELM's output, rounded to a level
    obs_scale: np.ndarray  # (4,)
    force_levels: np.ndarray  # (A,) fractions of max_force
    max_force: float  # N
    action_input_gain: float
    q_head: str  # "value_force" or "single"
    activation: str
    q_w: np.ndarray  # (5, n)
    q_b: np.ndarray  # (n,)
    q_beta: np.ndarray  # (n + 1, 2)
    actor_w: np.ndarray  # (4, n)
    actor_b: np.ndarray  # (n,)
    actor_beta: np.ndarray  # (n + 1, 1)
    env: dict
    meta: dict
    kind: str = "q_elm"
    # (4,) the action ELM's input divisors; None (a file from before the field): obs_scale
    actor_obs_scale: np.ndarray | None = None

    def __post_init__(self):
        if self.actor_obs_scale is None:
            object.__setattr__(self, "actor_obs_scale", self.obs_scale)

    def scaled(self, obs) -> np.ndarray:
        """The evaluation ELM's input: ``obs / obs_scale``."""
        obs = np.asarray(obs, _F32).reshape(4)
        return (obs / self.obs_scale).astype(_F32)

    def actor_scaled(self, obs) -> np.ndarray:
        """The action ELM's input: ``obs / actor_obs_scale``."""
        obs = np.asarray(obs, _F32).reshape(4)
        return (obs / self.actor_obs_scale).astype(_F32)

    def q_values(self, obs) -> np.ndarray:
        """Q(s, a) for every level a of ``force_levels``, shape (A,)."""
        s = self.scaled(obs)
        out = np.empty(len(self.force_levels), _F32)
        for i, lv in enumerate(self.force_levels):
            x = np.concatenate([s, np.asarray([_F32(self.action_input_gain) * lv], _F32)])
            h = features(self.q_w, self.q_b, x, self.activation)
            q = np.sum(h * self.q_beta[:, 0])
            if self.q_head == "value_force":
                q = q + lv * np.sum(h * self.q_beta[:, 1])
            out[i] = q
        return out

    def actor_level(self, obs) -> float:
        """The action ELM's output, a force level clipped to [-1, 1]."""
        h = features(self.actor_w, self.actor_b, self.actor_scaled(obs), self.activation)
        return float(np.clip(np.sum(h * self.actor_beta[:, 0]), -1.0, 1.0))

    def level_index(self, obs) -> int:
        """Index into ``force_levels`` of the level nearest the action ELM's output (first
        on ties)."""
        return int(np.argmin(np.abs(self.force_levels - _F32(self.actor_level(obs)))))

    def level(self, obs) -> float:
        return float(self.force_levels[self.level_index(obs)])

    def force(self, obs) -> float:
        """The driving force in newtons for observation [theta, theta_dot, x, x_dot]."""
        return float(_F32(self.level(obs)) * _F32(self.max_force))


@dataclass(frozen=True)
class ActorCriticController:
    """A loaded ``kind = "actor_critic"`` controller: the greedy policy of
    ``baselines.adhdp.act_greedy`` (Si & Wang 2001's action net, bias-free):
    ``u = g(g(s W1) . w2)``, level ``force_levels[1]`` (+1) where ``u >= 0`` else
    ``force_levels[0]`` (-1); ``force(obs)`` in newtons."""

    obs_scale: np.ndarray  # (4,)
    force_levels: np.ndarray  # (2,): [level where u < 0, level where u >= 0]
    max_force: float  # N
    activation: str  # g, on the hidden and the output unit of the actor
    actor_w1: np.ndarray  # (4, h)
    actor_w2: np.ndarray  # (h,)
    critic_w1: np.ndarray  # (5, h)
    critic_w2: np.ndarray  # (h,)
    env: dict
    meta: dict
    kind: str = "actor_critic"
    policy: str = "actor_sign"

    def scaled(self, obs) -> np.ndarray:
        obs = np.asarray(obs, _F32).reshape(4)
        return (obs / self.obs_scale).astype(_F32)

    def actor_u(self, obs) -> float:
        """The action net's continuous output u in (-1, 1)."""
        h = activate(np.sum(self.scaled(obs)[:, None] * self.actor_w1, axis=0),
                     self.activation)
        return float(activate(np.sum(h * self.actor_w2), self.activation))

    def critic_value(self, obs, u: float | None = None) -> float:
        """The critic's J(s, u) (linear output); ``u`` defaults to the actor's output, as
        in training (the critic sees the continuous u, not the applied level)."""
        u = self.actor_u(obs) if u is None else u
        x = np.concatenate([self.scaled(obs), np.asarray([u], _F32)])
        h = activate(np.sum(x[:, None] * self.critic_w1, axis=0), self.activation)
        return float(np.sum(h * self.critic_w2))

    def level_index(self, obs) -> int:
        """1 where u >= 0, else 0 (``adhdp._level``; u = 0 counts as positive)."""
        return int(self.actor_u(obs) >= 0.0)

    def level(self, obs) -> float:
        return float(self.force_levels[self.level_index(obs)])

    def force(self, obs) -> float:
        """The driving force in newtons for observation [theta, theta_dot, x, x_dot]."""
        return float(_F32(self.level(obs)) * _F32(self.max_force))


_ARRAYS = {"q_w": 2, "q_b": 1, "q_beta": 2, "actor_w": 2, "actor_b": 1, "actor_beta": 2}
_AC_ARRAYS = {"actor_w1": 2, "actor_w2": 1, "critic_w1": 2, "critic_w2": 1}


def doc_actor_obs_scale(doc: dict) -> list:
    """The action ELM's input divisors of a ``q_elm`` document: its ``actor_obs_scale``, or
    ``obs_scale`` in a file from before that field (format versions 1 and 2)."""
    return doc.get("actor_obs_scale", doc["obs_scale"])


def _check_doc(doc, where: str) -> None:
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise FormatError(f"{where}: not an {FORMAT} file (field 'format' is "
                          f"{doc.get('format') if isinstance(doc, dict) else None!r})")
    v = doc.get("format_version")
    if v not in SUPPORTED_VERSIONS or isinstance(v, bool):
        raise FormatError(f"{where}: format_version {v!r} is not supported (this reader: "
                          f"{', '.join(map(str, SUPPORTED_VERSIONS))})")


def doc_kind(doc: dict, where: str = "controller") -> str:
    """The controller kind of a checked document: version 1 predates ``kind`` and only
    had kind q_elm."""
    if doc["format_version"] == 1:
        return "q_elm"
    kind = doc.get("kind")
    if kind not in KINDS:
        raise FormatError(f"{where}: field 'kind' is {kind!r}, expected one of "
                          f"{', '.join(KINDS)}")
    return kind


def _array_names(kind: str) -> dict:
    return _AC_ARRAYS if kind == "actor_critic" else _ARRAYS


def _ac_from_dict(doc: dict, arrays: dict | None, where: str) -> ActorCriticController:
    try:
        src = arrays if arrays is not None else {
            f"{net}_{f}": doc[net][f] for net in ("actor", "critic") for f in ("w1", "w2")}
        arr = {k: np.asarray(src[k], _F32) for k in _AC_ARRAYS}
        for k, nd in _AC_ARRAYS.items():
            if arr[k].ndim != nd or arr[k].size == 0:
                raise FormatError(f"{where}: {k} must be a non-empty array of {nd} "
                                  f"dimensions, got shape {arr[k].shape}")
        # the actor and the critic may differ in width (they never do in training)
        want = {"actor_w1": (4, arr["actor_w2"].shape[0]),
                "critic_w1": (5, arr["critic_w2"].shape[0])}
        for k, shape in want.items():
            if arr[k].shape != shape:
                raise FormatError(f"{where}: {k} has shape {arr[k].shape}, expected {shape}")
        ctl = ActorCriticController(
            obs_scale=np.asarray(doc["obs_scale"], _F32),
            force_levels=np.asarray(doc["force_levels"], _F32),
            max_force=float(doc["max_force_N"]),
            activation=str(doc["activation"]),
            env=dict(doc["env"]),
            meta={k: doc[k] for k in ("provenance", "format_version") if k in doc},
            policy=str(doc["policy"]),
            **arr,
        )
    except KeyError as e:
        raise FormatError(f"{where}: missing field {e.args[0]!r}") from None
    if ctl.policy != "actor_sign":
        raise FormatError(f"{where}: unknown policy {ctl.policy!r} for kind actor_critic "
                          "(expected 'actor_sign')")
    activate(np.zeros(1, _F32), ctl.activation)
    if ctl.obs_scale.shape != (4,) or ctl.force_levels.shape != (2,):
        raise FormatError(f"{where}: obs_scale must hold 4 numbers and force_levels 2 "
                          "(kind actor_critic)")
    return ctl


def from_dict(doc: dict, arrays: dict | None = None,
              where: str = "controller") -> Controller | ActorCriticController:
    """A controller from the parsed ``controller.json`` (its ``kind`` picks the class);
    ``arrays`` (e.g. from ``controller.npz``) replaces the JSON's lists when given."""
    _check_doc(doc, where)
    if doc_kind(doc, where) == "actor_critic":
        return _ac_from_dict(doc, arrays, where)
    if doc.get("policy") in RETIRED_POLICIES:
        raise FormatError(f"{where}: {RETIRED_POLICIES[doc['policy']]}")
    try:
        src = arrays if arrays is not None else {
            f"{net}_{f}": doc[net][f] for net in ("q", "actor") for f in ("w", "b", "beta")}
        arr = {k: np.asarray(src[k], _F32) for k in _ARRAYS}
        for k, nd in _ARRAYS.items():
            if arr[k].ndim != nd:
                raise FormatError(f"{where}: {k} must have {nd} dimensions, "
                                  f"got shape {arr[k].shape}")
        n = arr["q_b"].shape[0]
        want = {"q_w": (5, n), "q_beta": (n + 1, 2), "actor_w": (4, arr["actor_b"].shape[0]),
                "actor_beta": (arr["actor_b"].shape[0] + 1, 1)}
        for k, shape in want.items():
            if arr[k].shape != shape:
                raise FormatError(f"{where}: {k} has shape {arr[k].shape}, expected {shape}")
        if doc["format_version"] >= 3 and "actor_obs_scale" not in doc:
            raise FormatError(f"{where}: missing field 'actor_obs_scale' (required since "
                              f"format_version 3)")
        ctl = Controller(
            policy=str(doc["policy"]),
            obs_scale=np.asarray(doc["obs_scale"], _F32),
            actor_obs_scale=np.asarray(doc_actor_obs_scale(doc), _F32),
            force_levels=np.asarray(doc["force_levels"], _F32),
            max_force=float(doc["max_force_N"]),
            action_input_gain=float(doc["action_input_gain"]),
            q_head=str(doc["q_head"]),
            activation=str(doc["activation"]),
            env=dict(doc["env"]),
            meta={k: doc[k] for k in ("provenance", "format_version") if k in doc},
            **arr,
        )
    except KeyError as e:
        raise FormatError(f"{where}: missing field {e.args[0]!r}") from None
    if ctl.policy not in POLICIES:
        raise FormatError(f"{where}: unknown policy {ctl.policy!r}")
    if ctl.q_head not in ("value_force", "single"):
        raise FormatError(f"{where}: unknown q_head {ctl.q_head!r}")
    activate(np.zeros(1, _F32), ctl.activation)
    if ctl.obs_scale.shape != (4,) or ctl.force_levels.ndim != 1 or not len(ctl.force_levels):
        raise FormatError(f"{where}: obs_scale must hold 4 numbers and force_levels >= 1")
    if ctl.actor_obs_scale.shape != (4,):
        raise FormatError(f"{where}: actor_obs_scale must hold 4 numbers, got shape "
                          f"{ctl.actor_obs_scale.shape}")
    return ctl


def load(path) -> Controller | ActorCriticController:
    """Loads ``controller.json`` (or the folder holding it), either kind. If a
    ``controller.npz`` lies beside it, its arrays are used (the same numbers, exactly)."""
    path = Path(path)
    if path.is_dir():
        path = path / "controller.json"
    if path.suffix == ".npz":
        path = path.with_suffix(".json")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise FormatError(f"{path}: cannot read controller JSON ({e})") from None
    _check_doc(doc, str(path))  # before the npz: its array names depend on the kind
    names = _array_names(doc_kind(doc, str(path)))
    npz = path.with_suffix(".npz")
    arrays = None
    if npz.exists():
        try:
            with np.load(npz, allow_pickle=False) as d:
                arrays = {k: d[k] for k in names if k in d.files}
        except Exception as e:  # a damaged zip raises BadZipFile, EOFError, zlib.error, ...
            raise FormatError(f"{npz}: not a readable .npz (truncated or corrupt? "
                              f"{type(e).__name__}: {e})") from None
        if len(arrays) != len(names):
            raise FormatError(f"{npz}: missing arrays "
                              f"{sorted(set(names) - set(arrays))}")
    return from_dict(doc, arrays, str(path))


# ------------------------------------------------------------------ the robot, in NumPy


def _inertia(th, p):
    c, s = np.cos(th), np.sin(th)
    jm = p["n"] ** 2 * p["J_m"]
    m_xx = p["m"] + 2 * p["m_w"] + 2 * (p["J_w"] + jm) / p["R"] ** 2
    m_xt = p["m"] * p["L"] * c - 2 * jm / p["R"]
    m_tt = p["m"] * p["L"] ** 2 + p["J_theta"] + 2 * jm
    i_phi = (2 * p["m_w"] * p["f"] ** 2 + 2 * (p["J_w"] + jm) * p["f"] ** 2 / p["R"] ** 2
             + 2 * p["J_wd"] + p["J_phi"] * c**2 + (p["J_roll"] + p["m"] * p["L"] ** 2) * s**2)
    di_phi = 2 * (p["J_roll"] + p["m"] * p["L"] ** 2 - p["J_phi"]) * s * c
    return m_xx, m_xt, m_tt, i_phi, di_phi


def dynamics(y: np.ndarray, u: np.ndarray, p: dict) -> np.ndarray:
    """dy/dt for ``y = [theta, theta_dot, x, x_dot, phi, phi_dot]``, ``u = [M_l, M_r]``
    (N m): the Euler-Lagrange equations of ``envs/twip.py`` (derived in docs/robot.md)."""
    th, thd, xd, phd = y[0], y[1], y[3], y[5]
    tau_l, tau_r = u[0], u[1]
    s = np.sin(th)
    m_xx, m_xt, m_tt, i_phi, di_phi = _inertia(th, p)
    R, f, f_m, f_w = p["R"], p["f"], p["f_m"], p["f_w"]
    slip = xd / R - thd
    q_x = (tau_l + tau_r) / R - (2 / R) * (f_m * slip + f_w * xd / R)
    q_th = -(tau_l + tau_r) + 2 * f_m * slip
    q_ph = (f / R) * (tau_r - tau_l) - 2 * (f_m + f_w) * f**2 / R**2 * phd
    rhs_x = q_x + p["m"] * p["L"] * s * thd**2
    rhs_th = q_th + p["m"] * p["g"] * p["L"] * s + 0.5 * di_phi * phd**2
    det = m_xx * m_tt - m_xt**2
    xdd = (m_tt * rhs_x - m_xt * rhs_th) / det
    thdd = (m_xx * rhs_th - m_xt * rhs_x) / det
    phdd = (q_ph - di_phi * thd * phd) / i_phi
    return np.asarray([thd, thdd, xd, xdd, phd, phdd], _F32)


def _params(env: dict) -> dict:
    # Python floats, as in envs.twip: under NumPy >= 2 (NEP 50) a Python float meeting a
    # float32 array stays float32, and constant sub-expressions are formed in double, the
    # same promotion rules as JAX's weak types
    return {k: float(v) for k, v in env.items() if isinstance(v, (int, float))}


def integrate(y: np.ndarray, u: np.ndarray, env: dict) -> np.ndarray:
    """One sampling step ``dt``: classic RK4 with ``substeps`` sub-steps, ``u`` held."""
    p = _params(env)
    substeps = int(env.get("substeps", 1))
    h = float(env["dt"]) / substeps
    y = np.asarray(y, _F32)
    u = np.asarray(u, _F32)
    for _ in range(substeps):
        k1 = dynamics(y, u, p)
        k2 = dynamics(y + 0.5 * h * k1, u, p)
        k3 = dynamics(y + 0.5 * h * k2, u, p)
        k4 = dynamics(y + h * k3, u, p)
        y = (y + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)).astype(_F32)
    return y


def step(y: np.ndarray, force: float, env: dict):
    """Applies driving force ``force`` (N, clipped to +-max_force times the battery's
    ``supply``, times ``force_gain``, as ``envs.twip.applied_force``; equal wheel torques
    F R / 2) for one step. Returns ``(y_next, reward, done)`` like ``envs.twip.step``:
    a non-finite result keeps ``y`` and ends the trial; reward 0 when
    |theta| < reward_band else -1; done when |theta| > theta_threshold or |x| > x_threshold."""
    limit = _F32(env["max_force"]) * _F32(env.get("supply", 1.0))
    f = np.clip(_F32(force), -limit, limit) * _F32(env.get("force_gain", 1.0))
    tau = _F32(f * float(env["R"]) / 2)
    y = np.asarray(y, _F32)
    y1 = integrate(y, np.asarray([tau, tau], _F32), env)
    nonfinite = not bool(np.all(np.isfinite(y1)))
    if nonfinite:
        y1 = y
    fell = abs(float(y1[0])) > float(_F32(env["theta_threshold"]))
    x_out = abs(float(y1[2])) > float(_F32(env["x_threshold"]))
    in_band = abs(float(y1[0])) < float(_F32(env["reward_band"])) and not nonfinite
    return y1, (0.0 if in_band else -1.0), bool(fell or x_out or nonfinite)


def initial_state(env: dict, rng: np.random.Generator) -> np.ndarray:
    """A reset state: each component uniform in [-w, w], w the ``init_*`` half-widths."""
    half = np.asarray([env.get(f"init_{k}", 0.0) for k in
                       ("theta", "theta_dot", "x", "x_dot", "phi", "phi_dot")], _F32)
    return (rng.uniform(-1.0, 1.0, 6).astype(_F32) * half).astype(_F32)


def run_trial(ctl: Controller | ActorCriticController, y0=None, max_steps: int = 1500,
              env: dict | None = None, seed: int = 0) -> dict:
    """One trial of ``ctl`` on the NumPy robot from ``y0`` (6 numbers; default: a reset
    state drawn with ``seed``) until it falls or ``max_steps``. Returns ``states``
    (T + 1, 6), ``forces`` (T,) in N, ``rewards`` (T,), ``steps`` T, ``fell``, ``time_s``."""
    env = ctl.env if env is None else env
    y = (initial_state(env, np.random.default_rng(seed)) if y0 is None
         else np.asarray(y0, _F32).reshape(6))
    states, forces, rewards, fell = [y], [], [], False
    for _ in range(max_steps):
        f = ctl.force(y[:4])
        y, r, done = step(y, f, env)
        states.append(y)
        forces.append(f)
        rewards.append(r)
        if done:
            fell = True
            break
    return {"states": np.asarray(states, _F32), "forces": np.asarray(forces, _F32),
            "rewards": np.asarray(rewards, _F32), "steps": len(forces), "fell": fell,
            "time_s": len(forces) * float(env["dt"])}


def _main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m imqelm_jax.numpy_controller",
                                 description="simulate an exported controller in NumPy")
    ap.add_argument("controller", help="controller.json or its folder")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    try:
        ctl = load(a.controller)
    except FormatError as e:
        print(f"error: {e}", file=__import__("sys").stderr)
        return 2
    r = run_trial(ctl, max_steps=a.steps, seed=a.seed)
    th = r["states"][:, 0]
    print(f"{r['steps']} steps ({r['time_s']:.2f} s), "
          f"{'fell' if r['fell'] else 'still balancing'}; max |theta| = "
          f"{math.degrees(float(np.max(np.abs(th)))):.2f} deg")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
