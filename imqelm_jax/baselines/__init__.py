"""The literature's learners as algorithms of the protocol (issue 4 item 4):

* ``ase-ace``: ASE/ACE on 162 boxes (Barto, Sutton & Anderson 1983; pole.c), :mod:`.ase`;
* ``adhdp``: direct HDP / action-dependent HDP (Si & Wang 2001), :mod:`.adhdp`.

Importing this package registers both with :mod:`imqelm_jax.algorithms`.
"""

from __future__ import annotations

from imqelm_jax import algorithms
from imqelm_jax.algorithms import Algorithm, _keep_or_default
from imqelm_jax.baselines import adhdp, ase

algorithms.register(Algorithm(
    "ase-ace", ase, ase.ASEConfig, ase.validate, _keep_or_default(ase.ASEConfig),
    "ASE/ACE on 162 boxes (Barto, Sutton & Anderson 1983; pole.c)"))


def _adhdp_config(agent_cfg):
    # the "paper" preset's agent is an ADHDPConfig too (the ELM actor-critic reading, frozen
    # hidden layers): the baseline keeps only a config of its own kind, Si & Wang's
    # trainable nets, and otherwise starts from their published defaults
    if isinstance(agent_cfg, adhdp.ADHDPConfig) and not agent_cfg.freeze_hidden:
        return agent_cfg
    return adhdp.ADHDPConfig()


algorithms.register(Algorithm(
    "adhdp", adhdp, adhdp.ADHDPConfig, adhdp.validate, _adhdp_config,
    "direct HDP / ADHDP: action net 4-6-1, critic 5-6-1 (Si & Wang 2001)"))
