"""Physics environments: pure, unbatched, vmappable JAX functions (gymnax style)."""

from envs import cartpole, twip
from envs.base import Environment, make, names

__all__ = ["Environment", "cartpole", "make", "names", "twip"]
