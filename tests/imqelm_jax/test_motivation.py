import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from imqelm_jax import motivation as m


@settings(max_examples=50, deadline=None)
@given(st.floats(-50, 50), st.floats(0.01, 10))
def test_orientation_is_eq1(v, lam):
    expected = (1 - np.exp(-lam * v)) / (1 + np.exp(-lam * v))
    np.testing.assert_allclose(float(m.orientation(v, lam)), expected, atol=1e-5)


def test_orientation_is_finite_where_the_quotient_overflows():
    assert float(m.orientation(-1e4, 1.0)) == -1.0


def test_eq3_recursion_of_discounted_returns():
    r = jnp.asarray([-1.0, 0.0, -1.0, -1.0, 0.0, 0.0, -1.0])
    g = 0.86
    v_prev = m.discounted_return(r, g)  # V(t-1) over r(t), r(t+1), ...
    v_t = m.discounted_return(r[1:], g)
    np.testing.assert_allclose(v_prev, m.evaluation_backup(r[0], v_t, g), rtol=1e-6)
    assert abs(float(m.td_error(r[0], v_t, v_prev, g))) < 1e-6  # eq. 4 vanishes on truth


def test_reward_eq6_and_plain_rl():
    assert float(m.reward(-0.5, -1.0, xi=0.2, eta=1.0)) == -1.1
    assert float(m.reward(-0.5, -1.0, xi=0.0, eta=1.0)) == -1.0


def test_q_target_eq7():
    # kappa = 1 gives the Bellman backup, kappa -> 0 keeps Q
    assert np.isclose(float(m.q_target(-2.0, -1.0, -3.0, False, 0.86, 1.0)), -1 - 0.86 * 3)
    assert np.isclose(float(m.q_target(-2.0, -1.0, -3.0, False, 0.86, 0.92)),
                      -2 + 0.92 * (-1 - 0.86 * 3 + 2))


def test_fall_is_the_worst_evaluation():
    g = 0.86
    fall = float(m.q_target(0.0, -1.0, 0.0, True, g, 1.0))
    np.testing.assert_allclose(fall, -1 / (1 - g), rtol=1e-6)
    # staying up outside the band for ever is never worse than falling
    assert fall <= float(m.discounted_return(-jnp.ones(10_000), g)) + 1e-4


def test_external_reward_band():
    assert float(m.external_reward(0.02, 0.025)) == 0.0
    assert float(m.external_reward(-0.03, 0.025)) == -1.0
