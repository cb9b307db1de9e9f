"""The fast forms of eq. (3)'s regressor (``network/regressor.py``) against its reference
``regressor_terms``: the NumPy form bit for bit, the functional output to rounding, the exact widths."""

import numpy as np
import pytest
import torch

from afnc_torch.network import MATMUL_PAIRS, exact_exp, gfnn_forward, regressor_cpu, regressor_terms

from .conftest import tol


def _rules(u, r, s, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    c = (torch.rand(u, r, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
    w = (torch.rand(u, r, generator=g, dtype=torch.float64) * 0.9 + 0.1).to(dtype)
    W = torch.randn(u, r + 1, s, generator=g, dtype=torch.float64).to(dtype)
    return c, w, W


def _inputs(shape, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(shape, generator=g, dtype=torch.float64) * 3 - 1.5).to(dtype)


@pytest.mark.parametrize("order", [1, 0])
@pytest.mark.parametrize("n", [0, 1, 7, 300])
def test_regressor_cpu_equals_regressor_terms_bit_for_bit(dtype, order, n):
    u, r = 9, 4
    c, w, _ = _rules(u, r, 1, dtype, seed=1)
    x = _inputs((n, r), dtype, seed=2)
    assert n * u < MATMUL_PAIRS  # (the difference-tensor branch, the one regressor_cpu follows)
    ref = regressor_terms(x, c, w, order, False)
    got = regressor_cpu(x.numpy(), c.numpy(), w.numpy(), order)
    assert got.dtype == ref.dtype and got.shape == ref.shape == (n, u * (r + 1 if order else 1))
    assert torch.equal(got, ref)
    arr = regressor_cpu(x.numpy(), c.numpy(), w.numpy(), order, as_numpy=True)
    assert isinstance(arr, np.ndarray) and np.array_equal(arr, ref.numpy())


@pytest.mark.parametrize("normalize", [False, True])
@pytest.mark.parametrize("order", [1, 0])
@pytest.mark.parametrize("shape", [(13,), (2, 5), (2048,)])  # (2048 x 24 rules: the matmul branch)
def test_gfnn_forward_equals_regressor_terms_times_w(dtype, order, normalize, shape):
    u, r, s = 24, 3, 2
    c, w, W = _rules(u, r, s, dtype, seed=3)
    W = W[:, : r + 1 if order else 1]
    x = _inputs(shape + (r,), dtype, seed=4)
    y = gfnn_forward(x, c, w, W, order=order, normalize=normalize)
    Phi = regressor_terms(x, c, w, order, normalize)
    rtol, atol = tol(dtype)
    torch.testing.assert_close(y, Phi @ W.reshape(-1, s), rtol=rtol, atol=atol)
    # no rules: zeros, as the empty regressor gives
    y0 = gfnn_forward(x, c[:0], w[:0], W[:0], order=order, normalize=normalize)
    assert torch.equal(y0, regressor_terms(x, c[:0], w[:0], order, normalize) @ W[:0].reshape(0, s))


def test_exact_exp_has_the_buffers_value_and_exps_gradient(dtype):
    g = torch.Generator().manual_seed(5)
    buf = (torch.rand(6, 3, generator=g, dtype=torch.float64) * 2 + 0.05).to(dtype)
    raw = buf.log().requires_grad_(True)
    out = exact_exp(raw, buf)
    assert torch.equal(out.detach(), buf)  # the buffer's value, bit for bit
    v = torch.randn(6, 3, generator=g, dtype=torch.float64).to(dtype)
    (grad,) = torch.autograd.grad((out * v).sum(), raw)
    assert torch.equal(grad, v * raw.detach().exp())  # the derivative of exp
    # where they disagree (the buffer written, not the log), exp(raw); another shape: exp(raw)
    far = buf.clone()
    far[0, 0] *= 1.5
    out = exact_exp(raw, far).detach()
    assert torch.equal(out[1:], buf[1:]) and out[0, 0] == raw.detach()[0, 0].exp()
    assert torch.equal(exact_exp(raw, buf[:2]).detach(), raw.detach().exp())
