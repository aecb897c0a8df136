"""IM-Q-ELM on JAX. Importing the package pins XLA:CPU's code generation (before JAX
starts), so that a run's result does not depend on its batch: ``host.CODEGEN_FLAGS``."""

from imqelm_jax import host as _host

_host.pin_codegen()
