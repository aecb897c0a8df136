"""The literature's learners, as algorithms of the protocol (registered by
:mod:`imqelm_jax.algorithms`):

* ``ase-ace``: ASE/ACE on 162 boxes (Barto, Sutton & Anderson 1983; pole.c), :mod:`.ase`;
* ``adhdp``: direct HDP / action-dependent HDP (Si & Wang 2001), :mod:`.adhdp` (its
  frozen-hidden-layer variant is the gradient reading ``im-elm-ac-grad``).
"""
