"""The registry of learning algorithms the protocol can run.

An algorithm is a module of pure, unbatched functions with the same signatures as
:mod:`imqelm_jax.agent` (``init, act, act_greedy, observe, store, solve, on_failure``)
plus a frozen config dataclass with a ``solve_every`` field (the protocol's block size).
``im-q-elm`` and its plain-RL ablation ``q-elm`` are one module with one switch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple


class Algorithm(NamedTuple):
    name: str
    module: Any
    config_cls: type
    validate: Callable[[Any], Any]  # raises ConfigError naming the field
    adapt: Callable[[Any], Any]  # the preset's agent config -> this algorithm's config
    description: str


_REGISTRY: dict[str, Algorithm] = {}


def paper_elm_ac():
    """The ELM actor-critic reading as the "paper" preset runs it.

    Within the paper's structure: 8 hidden units per ELM (frozen: extreme learning
    machines), gamma 0.86, the §4.1 band reward. Our choices, where the paper gives no
    value (measured in ``docs/learning.md`` and the README's grid): the IM weights of eqs.
    1 and 6, xi = 2 and lam = 4 (eta = 1); random hidden weights drawn from U[-2, 2] on
    the scaled inputs (``init_range``; with U[-1, 1], Si & Wang's range, fewer runs
    balance; the evaluation ELM's hidden layer is then rescaled once, at the first step,
    to max |w| = 1 by Si & Wang's critic weight clip, and fixed from there on); and both
    ELMs re-drawn when learning stalls (``reinit_when_stuck``: the last 6 trials' lengths
    all within 100 steps of each other), the ELM way to leave a bad random hidden layer.
    Chosen on seeds 0-63 (a 64-seed screen and a 64-seed xi x lam grid); 1024 other seeds
    (``--seed 1``) check it."""
    from imqelm_jax.baselines import adhdp

    return adhdp.ADHDPConfig(n_hidden=8, gamma=0.86, reward="band", freeze_hidden=True,
                             xi=2.0, lam=4.0, init_range=2.0, reinit_when_stuck=True,
                             stuck_diff=100)


def register(alg: Algorithm) -> None:
    _REGISTRY[alg.name] = alg


def names() -> tuple[str, ...]:
    _load_builtin()
    return tuple(_REGISTRY)


def get(name: str) -> Algorithm:
    _load_builtin()
    if name not in _REGISTRY:
        from imqelm_jax.config import ConfigError

        raise ConfigError(f"algo must be one of {', '.join(_REGISTRY)}; got {name!r}")
    return _REGISTRY[name]


def _keep_or_default(cls):
    def adapt(agent_cfg):
        return agent_cfg if isinstance(agent_cfg, cls) else cls()

    return adapt


_loaded = False


def _load_builtin() -> None:
    global _loaded
    if _loaded:
        return
    from imqelm_jax import agent
    from imqelm_jax.config import AgentConfig, validate_agent

    def im(on: bool):
        def adapt(a):
            a = a if isinstance(a, AgentConfig) else AgentConfig()
            return dataclasses.replace(a, intrinsic=on)

        return adapt

    register(Algorithm("im-q-elm", agent, AgentConfig, validate_agent, im(True),
                       "IM-Q-ELM: Q-learning with ELMs and the intrinsic reward of eq. 6"))
    register(Algorithm("q-elm", agent, AgentConfig, validate_agent, im(False),
                       "plain-RL ablation: the same agent with xi = 0 (Figs. 8, 9)"))
    from imqelm_jax.baselines import adhdp

    def elm_ac(on: bool):
        def adapt(a):
            a = (a if isinstance(a, adhdp.ADHDPConfig) and a.freeze_hidden
                 else paper_elm_ac())
            return dataclasses.replace(a, intrinsic=on)

        return adapt

    register(Algorithm("im-elm-ac", adhdp, adhdp.ADHDPConfig, adhdp.validate, elm_ac(True),
                       "IM-Q-ELM read as an ELM actor-critic: action ELM Net(4,8,1) and "
                       "evaluation ELM Net(5,8,1) with fixed random hidden layers, output "
                       "weights by the eq. 4 TD error, R = xi H + eta r (eq. 6)"))
    register(Algorithm("elm-ac", adhdp, adhdp.ADHDPConfig, adhdp.validate, elm_ac(False),
                       "the same ELM actor-critic with xi = 0 (plain RL)"))
    _loaded = True
    from imqelm_jax import baselines  # noqa: F401  (registers ase-ace and adhdp)
