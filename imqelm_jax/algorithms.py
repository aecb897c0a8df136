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
    _loaded = True
    from imqelm_jax import baselines  # noqa: F401  (registers ase-ace and adhdp)
