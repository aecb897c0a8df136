import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imqelm_jax import agent as A
from imqelm_jax import checkpoint
from imqelm_jax import protocol as P


def test_restored_agents_act_exactly_as_before(small_cfg, tmp_path):
    runner = P.make_runner(small_cfg)
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    st = P.run_batch(runner, keys)
    checkpoint.save(tmp_path / "ck", st, 7, {"note": "test"})
    back, next_chunk, meta = checkpoint.restore(tmp_path / "ck", runner.init(keys))
    assert next_chunk == 7 and meta["note"] == "test"
    for a, b in zip(jax.tree.leaves(st), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    obs = jax.random.uniform(jax.random.PRNGKey(0), (64, 4), minval=-0.1, maxval=0.1)
    act = jax.vmap(jax.vmap(lambda ag, o: A.act_greedy(ag, o, small_cfg.agent),
                            in_axes=(None, 0)), in_axes=(0, None))
    np.testing.assert_array_equal(act(st.agent, obs), act(back.agent, obs))


def test_missing_checkpoint_names_the_folder(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="no finished checkpoint"):
        checkpoint.restore(tmp_path / "nothing", {"x": jnp.zeros(2)})
