import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imqelm_jax import elm


def _data(n, k=6, m=2, seed=0):
    rng = np.random.default_rng(seed)
    return (jnp.asarray(rng.normal(size=(n, k)), jnp.float32),
            jnp.asarray(rng.normal(size=(n, m)), jnp.float32))


def test_exact_fit_when_samples_not_more_than_hidden_units():
    net = elm.init(jax.random.PRNGKey(0), 3, 16, 1)
    x = jax.random.normal(jax.random.PRNGKey(1), (10, 3))
    t = jnp.sin(x.sum(1, keepdims=True))
    h = jax.vmap(elm.features, in_axes=(None, 0))(net, x)
    beta = elm.solve(h, t, ridge=1e-8)
    pred = jax.vmap(elm.predict, in_axes=(None, 0))(net._replace(beta=beta), x)
    np.testing.assert_allclose(pred, t, atol=1e-3)


def test_os_elm_chunks_equal_batch_solve():
    h, t = _data(120)
    ridge = 1e-2
    batch = elm.solve(h, t, ridge)
    st = elm.rls_init(h.shape[1], t.shape[1], ridge)
    for i in range(0, 120, 40):
        st = elm.rls_update(st, h[i:i + 40], t[i:i + 40])
    np.testing.assert_allclose(st.beta, batch, rtol=1e-3, atol=1e-4)


def test_rank_one_rls_equals_batch_solve():
    h, t = _data(60)
    st = elm.rls_init(h.shape[1], t.shape[1], 1e-2)
    for i in range(60):
        st = elm.rls_update_one(st, h[i], t[i])
    np.testing.assert_allclose(st.beta, elm.solve(h, t, 1e-2), rtol=1e-3, atol=1e-4)


def test_weighted_solve_ignores_zero_weight_rows():
    h, t = _data(50)
    w = jnp.concatenate([jnp.ones(30), jnp.zeros(20)])
    np.testing.assert_allclose(elm.solve(h, t, 1e-3, w), elm.solve(h[:30], t[:30], 1e-3),
                               rtol=1e-4, atol=1e-5)


def test_solve_is_vmappable_over_networks():
    h, t = _data(40)
    hb = jnp.stack([h, 2 * h])
    betas = jax.vmap(elm.solve, in_axes=(0, None, None))(hb, t, 1e-3)
    np.testing.assert_allclose(betas[0], elm.solve(h, t, 1e-3), rtol=1e-5)


def test_bipolar_sigmoid_is_the_quotient_form():
    z = jnp.linspace(-5, 5, 11)
    np.testing.assert_allclose(elm.activate(z), (1 - jnp.exp(-z)) / (1 + jnp.exp(-z)), atol=1e-6)
    with pytest.raises(ValueError, match="activation"):
        elm.activate(z, "nope")


def test_hidden_layer_is_drawn_in_range():
    net = elm.init(jax.random.PRNGKey(3), 4, 8, 1, weight_range=0.5, bias_range=0.25)
    assert float(jnp.max(jnp.abs(net.w))) <= 0.5 and float(jnp.max(jnp.abs(net.b))) <= 0.25
    assert net.beta.shape == (9, 1) and float(jnp.abs(net.beta).sum()) == 0.0
