"""GFNNLearner.fit over successive chunks, the recursive mode's default, and load order of the states."""

import warnings

import pytest
import torch

from afnc_torch import GFNN, GFNNConfig, GFNNLearner

F64 = torch.float64


def _data(n=300, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 2, generator=g, dtype=F64) * 4 - 2
    return x, (torch.sin(x[:, 0]) * torch.cos(x[:, 1])).unsqueeze(1)


def _rmse(model, x, t):
    with torch.no_grad():
        return float((model(x) - t).square().mean().sqrt())


def _fit(cfg, x, t, chunks=1):
    model = GFNN(2, 1, dtype=F64)
    lrn = GFNNLearner(model, cfg)
    hist = []
    n = x.shape[0]
    for i in range(chunks):
        s = slice(i * n // chunks, (i + 1) * n // chunks)
        hist += lrn.fit(x[s], t[s])
    return model, lrn, hist


@pytest.mark.parametrize("consequents", ["batch", "recursive"])
def test_chunks_equal_one_call_when_range_and_n_are_given(consequents):
    """With the whole data's input_range and n_samples in the config, 3 chunks are the same pass as one
    call: identical records and identical parameters (bit for bit), and no warning."""
    x, t = _data(120)
    o = x[:, 0].argsort()  # chunks that cover disjoint parts of x1: the hardest case
    x, t = x[o], t[o]
    rng = (tuple(x.amin(0).tolist()), tuple(x.amax(0).tolist()))
    cfg = GFNNConfig(input_range=rng, n_samples=120, consequents=consequents, window=50)
    m1, _, h1 = _fit(cfg, x, t)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m3, l3, h3 = _fit(cfg, x, t, chunks=3)
    assert h1 == h3 and l3.n_samples == 120
    for name in ("centers", "widths", "weight"):
        assert torch.equal(getattr(m1, name), getattr(m3, name)), name


def test_later_chunks_accumulate_n_samples_and_grow_the_range_with_a_warning():
    x, t = _data(300)
    o = x[:, 0].argsort()
    x, t = x[o], t[o]
    model = GFNN(2, 1, dtype=F64)
    lrn = GFNNLearner(model, GFNNConfig())
    lrn.fit(x[:100], t[:100])
    assert lrn.n_samples == 100
    with pytest.warns(UserWarning, match=r"leaves the input range taken from the first chunk: x1 in .*grows"):
        lrn.fit(x[100:200], t[100:200])
    assert lrn.n_samples == 200
    with pytest.warns(UserWarning, match="x1 in"):
        lrn.fit(x[200:], t[200:])
    assert lrn.n_samples == 300 and lrn.num_seen == 300
    torch.testing.assert_close(lrn.input_min, x.amin(0), rtol=0, atol=0)
    torch.testing.assert_close(lrn.input_max, x.amax(0), rtol=0, atol=0)
    # a chunk inside the range: no warning; n_samples keeps counting
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lrn.fit(x[100:110], t[100:110])
    assert lrn.n_samples == 310
    # the flags travel with the state: a resumed learner goes on the same way
    m2 = GFNN(2, 1, dtype=F64)
    m2.load_state_dict(model.state_dict())
    l2 = GFNNLearner(m2, GFNNConfig())
    l2.load_state_dict(lrn.state_dict())
    l2.fit(x[:5], t[:5])
    assert l2.n_samples == 315


def test_a_configured_range_is_kept_and_scaled_networks_warn_that_it_stays():
    x, t = _data(60)
    lrn = GFNNLearner(GFNN(2, 1, dtype=F64), GFNNConfig(input_range=((-2, -2), (2, 2)), n_samples=60))
    lrn.fit(x[:30], t[:30])
    lrn.fit(x[30:] * 1.5, t[30:])  # outside the configured range: the user's range is kept as given
    assert lrn.input_min.tolist() == [-2.0, -2.0] and lrn.n_samples == 60
    # scale_inputs: the network's scaling is fixed once it has rules, so the range cannot grow
    model = GFNN(2, 1, dtype=F64)
    lrn = GFNNLearner(model, GFNNConfig(scale_inputs=True))
    lrn.fit(x[:30] * 0.5, t[:30])
    lo = lrn.input_min.clone()
    scale = model.input_scale.clone()
    with pytest.warns(UserWarning, match="scaling is fixed"):
        lrn.fit(x[30:], t[30:])
    assert torch.equal(lrn.input_min, lo) and torch.equal(model.input_scale, scale)


def test_recursive_default_is_about_as_accurate_as_batch():
    """The recursive mode a user meets first (GFNNConfig(consequents="recursive")) re-solves the window
    after structure edits (rls_refit=True). Measured on this 300-sample function (float64): batch RMSE
    0.0144, recursive default 0.0139, plain RLS (rls_refit=False) 0.138. Bound: 2x batch."""
    x, t = _data(300)
    assert GFNNConfig().rls_refit is True
    batch = _rmse(_fit(GFNNConfig(), x, t)[0], x, t)
    rec = _rmse(_fit(GFNNConfig(consequents="recursive"), x, t)[0], x, t)
    plain = _rmse(_fit(GFNNConfig(consequents="recursive", rls_refit=False), x, t)[0], x, t)
    assert batch < 0.03 and rec < 2 * batch
    assert plain > 3 * rec  # what the default avoids (measured 10x)


@pytest.mark.parametrize("consequents", ["batch", "recursive"])
def test_learner_state_before_the_network_is_refused(consequents):
    x, t = _data(40)
    model, lrn, _ = _fit(GFNNConfig(consequents=consequents, window=20), x, t)
    sd = lrn.state_dict()
    assert sd["num_rules"] == model.num_rules >= 1
    fresh = GFNNLearner(GFNN(2, 1, dtype=F64), GFNNConfig(consequents=consequents, window=20))
    with pytest.raises(ValueError, match="load the network's state first"):
        fresh.load_state_dict(sd)
    assert fresh.num_seen == 0  # unchanged
    # a state written before num_rules was stored: refused when the network has no rules
    old = {k: v for k, v in sd.items() if k not in ("num_rules", "range_from_data", "n_from_data")}
    with pytest.raises(ValueError, match="load the network's state first"):
        fresh.load_state_dict(old)
    # the right order works and continues identically
    m2 = GFNN(2, 1, dtype=F64)
    m2.load_state_dict(model.state_dict())
    l2 = GFNNLearner(m2, GFNNConfig(consequents=consequents, window=20))
    l2.load_state_dict(sd)
    xn, tn = _data(5, seed=3)
    assert lrn.fit(xn, tn) == l2.fit(xn, tn)
    assert torch.equal(model.weight, m2.weight)
