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
algorithms.register(Algorithm(
    "adhdp", adhdp, adhdp.ADHDPConfig, adhdp.validate, _keep_or_default(adhdp.ADHDPConfig),
    "direct HDP / ADHDP: action net 4-6-1, critic 5-6-1 (Si & Wang 2001)"))
