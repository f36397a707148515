"""Policies: initialisation, bounding layer, normalisation and the flat view."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ctpg.model.policies import MLP, Bounded, Normalised, PolicyError, flat_layout, from_flat, to_flat


def test_mlp_glorot_init_zero_biases_and_seeded():
    net = MLP([3, 10, 10, 3], ["tanh", "tanh", "linear"], seed=4)
    assert to_flat(net).size == 3 * 10 + 10 + 10 * 10 + 10 + 10 * 3 + 3 == 183
    for W, b in zip(net.weights, net.biases):
        a = np.sqrt(6.0 / (W.shape[0] + W.shape[1]))
        assert np.all(np.abs(np.asarray(W)) <= a) and np.all(np.asarray(b) == 0.0)
        assert np.std(np.asarray(W)) > 0.3 * a / np.sqrt(3)
    again = MLP([3, 10, 10, 3], ["tanh", "tanh", "linear"], seed=4)
    other = MLP([3, 10, 10, 3], ["tanh", "tanh", "linear"], seed=5)
    assert np.array_equal(to_flat(net), to_flat(again)) and not np.array_equal(to_flat(net), to_flat(other))


def test_bounded_outputs_strictly_inside():
    lo, hi = (1e-3, 1e-3, 1e-3), (4.0, 0.2, 2.0)
    pol = Bounded(MLP([3, 10, 3], ["tanh", "linear"], seed=0), lo, hi)
    xs = 5.0 * jax.random.normal(jax.random.PRNGKey(0), (500, 3))
    K = np.asarray(jax.vmap(pol)(xs))
    assert np.all(K > np.array(lo)) and np.all(K < np.array(hi))
    z = np.asarray(jax.vmap(pol.inner)(xs))
    np.testing.assert_allclose(K, np.array(lo) + (np.array(hi) - np.array(lo)) / (1 + np.exp(-z)), rtol=1e-12)


def test_normalised_divides_inputs():
    net = MLP([2, 2], ["linear"], seed=0)
    pol = Normalised(net, (2.0, 4.0))
    x = jnp.array([1.0, 3.0])
    np.testing.assert_allclose(np.asarray(pol(x)), np.asarray(net(x / jnp.array([2.0, 4.0]))))
    with pytest.raises(PolicyError, match="non-zero"):
        Normalised(net, (0.0, 1.0))


def test_flat_layout_round_trip():
    pol = Bounded(MLP([3, 4, 2], ["tanh", "linear"], seed=1), (0.0, 0.0), (1.0, 1.0))
    layout = flat_layout(pol)
    assert [(shape, start, stop) for _, shape, start, stop in layout] == [
        ((4, 3), 0, 12), ((2, 4), 12, 20), ((4,), 20, 24), ((2,), 24, 26)
    ]
    assert "weights" in layout[0][0]
    p = np.arange(26.0)
    back = from_flat(pol, p)
    np.testing.assert_array_equal(np.asarray(back.inner.weights[0]).ravel(), p[:12])
    np.testing.assert_array_equal(to_flat(back), p)
    with pytest.raises(PolicyError, match="shape"):
        from_flat(pol, np.zeros(5))


def test_bad_mlp_definitions():
    with pytest.raises(PolicyError, match="unknown activation 'swish'"):
        MLP([2, 2], ["swish"])
    with pytest.raises(PolicyError, match="needs 2 activations"):
        MLP([2, 3, 2], ["tanh"])
    with pytest.raises(PolicyError, match="unknown init"):
        MLP([2, 2], ["linear"], init="he")
    assert np.all(to_flat(MLP([2, 3], ["linear"], init="zeros")) == 0)
