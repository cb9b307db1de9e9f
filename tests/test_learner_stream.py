"""The online learner on a stream (issue 24): GFNNConfig.stream and the rule-churn warning."""

import warnings

import pytest
import torch

from afnc_torch import GFNN, GFNNConfig, GFNNLearner
from afnc_torch.learning.records import CHURN_EDITS, CHURN_SPAN, RuleChurnWarning

F64 = torch.float64
RANGE = ((-2.0, -2.0), (2.0, 2.0))


def _stream(n, seed=0):
    """benchmarks/learner_stream.py's stream: uniform on [-2, 2]^2, y = sin(x1) cos(x2)."""
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=g, dtype=F64) * 4 - 2
    return X, (torch.sin(X[:, 0]) * torch.cos(X[:, 1])).unsqueeze(1)


def test_stream_preset_needs_only_the_range_and_meets_the_target():
    """3,000 samples, one observe each: <= 20 rules and test RMSE <= 0.03 (issue 24's target; the time per
    sample is measured in benchmarks/learner_stream.py), no churn warning, and no three_phase refusal."""
    cfg = GFNNConfig.stream(RANGE)
    assert cfg.schedule == "exponential" and cfg.n_samples is None and cfg.input_range == RANGE
    X, T = _stream(5000)
    net = GFNN(2, 1, dtype=F64)
    learner = GFNNLearner(net, cfg)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuleChurnWarning)
        for x, t in zip(X[:3000].tolist(), T[:3000].tolist()):
            learner.observe(x, t)
    with torch.no_grad():
        rmse = float((net(X[3000:]) - T[3000:]).square().mean().sqrt())
    assert net.num_rules <= 20 and rmse <= 0.03, (net.num_rules, rmse)
    assert not learner.churn_warned


def test_stream_preset_takes_overrides_and_validates_them():
    cfg = GFNNConfig.stream(RANGE, max_rules=5, e_min=0.01)
    assert cfg.max_rules == 5 and cfg.e_min == 0.01 and cfg.consequents == "recursive"
    with pytest.raises(ValueError, match="input_range"):
        GFNNConfig.stream(((0.0,), (0.0,)))
    with pytest.raises(TypeError):
        GFNNConfig.stream(RANGE, no_such_field=1)


def test_refusals_name_the_stream_preset():
    learner = GFNNLearner(GFNN(2, 1, dtype=F64))
    with pytest.raises(ValueError, match=r"GFNNConfig\.stream"):
        learner.observe([0.0, 0.0], [0.0])
    learner = GFNNLearner(GFNN(2, 1, dtype=F64), GFNNConfig(input_range=RANGE))
    with pytest.raises(ValueError, match=r"three_phase.*GFNNConfig\.stream"):
        learner.observe([0.0, 0.0], [0.0])


def test_churning_configuration_warns_once():
    """The defaults on the Mackey-Glass training set add 126 rules and prune 121 in 500 samples (5 rules
    at the end): the learner says so, once, with the counts."""
    from afnc_torch.offline.datasets import DATASETS

    ds = DATASETS["mackey_glass"](dtype=F64)
    learner = GFNNLearner(GFNN(4, 1, dtype=F64), GFNNConfig())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        hist = learner.fit(ds.x_train, ds.t_train)
    churn = [w for w in caught if issubclass(w.category, RuleChurnWarning)]
    assert len(churn) == 1 and learner.churn_warned
    assert sum(r.added for r in hist) > 100 and sum(r.removed for r in hist) > 100
    msg = str(churn[0].message)
    assert "rule churn" in msg and f"last {CHURN_SPAN} samples" in msg and "k_err=0.01" in msg


@pytest.mark.parametrize("adds, removes, spread, warns", [
    (CHURN_EDITS, CHURN_EDITS, 1, True),
    (CHURN_EDITS, CHURN_EDITS, 0, False),  # all within the first CHURN_SPAN samples: a fresh learner
    (CHURN_EDITS - 1, CHURN_EDITS, 1, False),
    (CHURN_EDITS, CHURN_EDITS - 1, 1, False),
    (CHURN_EDITS, CHURN_EDITS, CHURN_SPAN // (CHURN_EDITS - 1), True),  # the first still in the span
    (CHURN_EDITS, CHURN_EDITS, CHURN_SPAN // (CHURN_EDITS - 1) + 1, False),  # ... and just out of it
])
def test_churn_threshold_boundaries(adds, removes, spread, warns):
    # spread 0: edits at samples 1..10, inside a fresh learner's first CHURN_SPAN samples; else from sample
    # CHURN_SPAN + 1 on, ``spread`` samples apart
    start, spread = (1, 1) if spread == 0 else (CHURN_SPAN + 1, spread)
    learner = GFNNLearner(GFNN(2, 1, dtype=F64), GFNNConfig.stream(RANGE))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for i in range(max(adds, removes)):
            learner._note_churn(start + i * spread, int(i < adds), int(i < removes))
    assert any(issubclass(w.category, RuleChurnWarning) for w in caught) == warns


def test_warn_churn_false_keeps_a_churning_learner_quiet_and_the_afnc_uses_it():
    """Churn past the threshold (as in the boundary test above) with ``warn_churn=False``: no warning;
    the AFNC's learner (rules that come and go with its short window by design) is built that way."""
    from afnc_torch import AFNC
    from afnc_torch.sim.experiment import ReproduceConfig, build

    learner = GFNNLearner(GFNN(2, 1, dtype=F64), GFNNConfig.stream(RANGE), warn_churn=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuleChurnWarning)
        for i in range(2 * CHURN_EDITS):
            learner._note_churn(CHURN_SPAN + 1 + i, 1, 1)
    assert not learner.churn_warned
    ctrl = build(ReproduceConfig())[2]
    assert isinstance(ctrl, AFNC) and ctrl.learner.warn_churn is False
