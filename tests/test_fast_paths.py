"""Fast paths against independent formulas written out here: the matrix-product branch of the squared
distances (taken from ``regressor.MATMUL_PAIRS`` sample x rule pairs on) and the learner's per-sample NumPy
evaluation, normalised (``normalize=True``) and not."""

import math

import numpy as np
import pytest
import torch

import afnc_torch.network.regressor as regressor_module
from afnc_torch import GFNN, GFNNConfig, GFNNLearner


def _rules(u, r, dtype, seed):
    g = torch.Generator().manual_seed(seed)
    c = (torch.rand(u, r, generator=g, dtype=torch.float64) * 2 - 1).to(dtype)
    w = (torch.rand(u, r, generator=g, dtype=torch.float64) * 0.9 + 0.1).to(dtype)
    W = torch.randn(u, r + 1, 2, generator=g, dtype=torch.float64).to(dtype)
    return c, w, W


def _direct_md2(x, c, w):
    """md_j^2 = sum_i ((x_i - c_ji) / sigma_ji)^2 by the definition (spec §1), in float64 from the same
    inputs, one rule at a time (no broadcasting trick shared with the library)."""
    x, c, w = (t.double() for t in (x, c, w))
    return torch.stack([(((x - c[j]) / w[j]) ** 2).sum(-1) for j in range(c.shape[0])], -1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("normalize", [False, True])
def test_matmul_distance_branch_equals_the_definition(dtype, normalize):
    u, r, n = 24, 6, 2048  # 49,152 pairs: above the 32,768 threshold, so firing() takes the matmul branch
    assert n * u >= regressor_module.MATMUL_PAIRS
    c, w, W = _rules(u, r, dtype, seed=1)
    net = GFNN(r, 2, normalize=normalize, dtype=dtype)
    net.add_rules(c, w, W)
    g = torch.Generator().manual_seed(2)
    x = (torch.rand(n, r, generator=g, dtype=torch.float64) * 2.4 - 1.2).to(dtype)
    md2 = _direct_md2(x, c, w)
    phi = torch.exp(-md2)
    if normalize:
        phi = phi / phi.sum(-1, keepdim=True)
    # rounding of the expansion x^2/s^2 - 2xc/s^2 + c^2/s^2: a few eps of the sum of its terms' sizes
    eps = torch.finfo(dtype).eps
    size = (((x.double().abs()[:, None, :] + c.double().abs()) / w.double()) ** 2).sum(-1)
    bound = 4 * (3 * r + 4) * eps * size  # (n, u) bound on |md2 error|
    got = net.firing(x).double()
    tiny = torch.finfo(dtype).tiny  # below it float32 underflows (subnormals carry no relative precision)
    if not normalize:
        assert bool(((got - phi).abs() <= phi * bound + 4 * eps * phi + tiny).all())
    else:  # each phi_j moves by <= phi_j * bound_j, the sum by the same; the ratio by twice the worst
        rel = 2 * bound.amax(-1, keepdim=True) + 8 * eps
        assert bool(((got - phi).abs() <= phi * rel + tiny).all())
    # and the regressor and output that use it
    terms = torch.cat([torch.ones(n, 1, dtype=torch.float64), x.double()], -1)  # (n, r + 1)
    Phi = (phi[:, :, None] * terms[:, None, :]).reshape(n, -1)  # rule-major
    torch.testing.assert_close(net.regressor(x).double(), Phi, rtol=1e-10 if dtype == torch.float64 else 1e-4,
                               atol=1e-12 if dtype == torch.float64 else 1e-5)
    # the other branch on the same inputs (the threshold moved above this batch) agrees to the same bound
    small = net.firing(x[:100]).double()  # 2,400 pairs: the difference-tensor branch
    torch.testing.assert_close(small, got[:100], rtol=1e-9 if dtype == torch.float64 else 1e-4, atol=0)


def _learner(normalize, order, seed):
    r = 3
    net = GFNN(r, 2, order=order, normalize=normalize, dtype=torch.float64)
    lo, hi = torch.full((r,), -2.0, dtype=torch.float64), torch.full((r,), 3.0, dtype=torch.float64)
    net.set_input_range(lo, hi)
    c, w, W = _rules(5, r, torch.float64, seed)
    net.add_rules(c, w, W[:, : net.num_terms])
    lrn = GFNNLearner(net, GFNNConfig(input_range=([-2.0] * r, [3.0] * r), n_samples=50))
    return net, lrn


@pytest.mark.parametrize("order", [1, 0])
@pytest.mark.parametrize("normalize", [False, True])
def test_learner_fast_evaluation_equals_the_definition(normalize, order):
    """The learner's per-sample evaluation (NumPy views on the CPU) gives md^2 and the rule-major Phi(x) of
    eq. (3) as written out here in Python floats: xn = (x - offset) / scale, phi_j = exp(-md_j^2) (divided
    by sum_k phi_k when normalised), Phi = [phi_j * terms(xn)]_j."""
    net, lrn = _learner(normalize, order, seed=3)
    A = lrn._arrays()
    assert A.xp is np  # the fast path
    g = torch.Generator().manual_seed(4)
    off, sc = net.input_offset.tolist(), net.input_scale.tolist()
    C, S = net.centers.tolist(), net.widths.tolist()
    for _ in range(50):
        x = torch.rand(3, generator=g, dtype=torch.float64) * 5 - 2
        md2, Phi = lrn._evaluate(x.numpy(), A)
        xn = [(xi - o) / s for xi, o, s in zip(x.tolist(), off, sc)]
        ref_md2 = [sum(((a - cj) / sj) ** 2 for a, cj, sj in zip(xn, C[j], S[j])) for j in range(len(C))]
        phis = [math.exp(-d) for d in ref_md2]
        if normalize:
            tot = sum(phis)
            phis = [p / tot for p in phis]
        terms = [1.0] + xn if order == 1 else [1.0]
        ref_Phi = [p * t for p in phis for t in terms]
        np.testing.assert_allclose(md2, ref_md2, rtol=64 * np.finfo(float).eps, atol=0)
        np.testing.assert_allclose(Phi, ref_Phi, rtol=1e-13, atol=1e-300)
        # and the network's own regressor (the torch path) to the same rounding
        torch_Phi = net.regressor(x[None]).detach().numpy()[0]
        np.testing.assert_allclose(torch_Phi, ref_Phi, rtol=1e-13, atol=1e-300)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("order", [1, 0])
def test_partial_regressors_equal_the_full_regressor_bit_for_bit(dtype, order):
    """The learner keeps its window regressor across samples and updates it by rows (new samples) and by
    columns (rules reshaped or added), through the NumPy variant ``regressor.regressor_cpu``: every row
    block and every rule's columns equal GFNN.regressor over the whole window exactly (the kept Phi is
    then a recomputation's, bit for bit)."""
    c, w, _ = _rules(9, 4, dtype, seed=7)
    net = GFNN(4, 2, order=order, dtype=dtype)
    net.add_rules(c, w)
    g = torch.Generator().manual_seed(8)
    X = (torch.rand(300, 4, generator=g, dtype=torch.float64) * 3 - 1.5).to(dtype)
    with torch.no_grad():
        full = net.regressor(X)
        C, S = net.centers.numpy(), net.widths.numpy()
        part = regressor_module.regressor_cpu
        rows = torch.cat([part(X[i:i + 7].numpy(), C, S, order) for i in range(0, 300, 7)])
        assert torch.equal(rows, full)
        p = net.num_terms
        for j in range(9):
            col = part(X.numpy(), C[j:j + 1], S[j:j + 1], order)
            assert torch.equal(col, full[:, j * p:(j + 1) * p])


def test_err_cholesky_numpy_tail_equals_the_torch_formula():
    """err_cholesky finishes in NumPy on the CPU; the result is the torch formula's bit for bit (and NaN
    where the formula gives NaN: the columns within tol of the span of the earlier ones)."""
    from afnc_torch.linalg import err_cholesky

    g = torch.Generator().manual_seed(9)
    H = torch.rand(120, 20, generator=g, dtype=torch.float64)
    H[:, 5] = H[:, 3] + 0.05 * torch.rand(120, generator=g, dtype=torch.float64)  # nearly dependent
    H[:, 9] = H[:, 1] - H[:, 2] + 0.05 * torch.rand(120, generator=g, dtype=torch.float64)
    T = torch.randn(120, 3, generator=g, dtype=torch.float64)
    got = err_cholesky(H, T, tol=0.3)
    A = torch.cat([H, T], 1)
    G = A.T @ A
    L = torch.linalg.cholesky(G)
    M = 20
    hh, rkk = G.diagonal()[:M], L.diagonal()[:M].square()
    tt = T.square().sum(0)
    ref = L[M:, :M].T.square() / tt
    dead = (rkk <= 0.09 * hh) | (rkk == 0)
    ref[dead] = float("nan")
    assert 0 < int(dead.sum()) < M  # both kinds of column occur
    assert torch.equal(got.isnan(), ref.isnan())
    assert torch.equal(got.nan_to_num(-1.0), ref.nan_to_num(-1.0))
