"""What the AFNC's learner takes from the closed loop (seventh session, issue 20's payload step): the memory
that shortens while the arm tracks badly (``AFNCConfig.memory_error``, ``learning_rules.TrackingMemory``)
and one width shrink per rule and filter window (``GFNNConfig.width_every``)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import pytest
import torch

from afnc_torch import GFNN, GFNNConfig, GFNNLearner
from afnc_torch.control import AFNC, AFNCConfig, TrackingMemory, learning_rules
from afnc_torch.sensing import sensing_preset
from afnc_torch.sim.experiment import ReproduceConfig, apply_override, build, run

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


# ---- the memory ---------------------------------------------------------------------------------------

def test_tracking_memory_is_the_configured_forgetting_up_to_the_reference_error():
    mem = TrackingMemory(0.95, 0.02)
    assert mem.forgetting(1.0) == 0.95  # not armed: the arm has not tracked yet (a cold start)
    mem.reset()
    assert mem.forgetting(0.0) == 0.95 and mem.armed  # the first sample starts the mean square
    for _ in range(50):
        assert mem.forgetting(0.019) == 0.95
    # a constant error: the mean square is its square; lambda = base ** (e / ref), at most base ** 2
    mem = TrackingMemory(0.95, 0.02)
    mem.armed = True
    lam = mem.forgetting(0.03)
    assert lam == pytest.approx(0.95 ** 1.5, rel=1e-12)
    mem = TrackingMemory(0.95, 0.02)
    mem.armed = True
    assert mem.forgetting(1.0) == 0.95 ** learning_rules.SHORTEST
    # the average has the configured memory's weights: after one large error, (1 - base) of it remains
    mem = TrackingMemory(0.95, 0.02)
    mem.forgetting(0.0)
    lam = mem.forgetting(1.0)
    assert mem.mean_square == pytest.approx(0.05, rel=1e-12)
    assert lam == pytest.approx(0.95 ** min(math.sqrt(0.05) / 0.02, 2.0))
    mem.reset()
    assert mem.mean_square is None and not mem.armed and mem.forgetting(float("nan")) == 0.95
    assert TrackingMemory(1.0, 0.02).forgetting(1.0) == 1.0  # no forgetting: nothing to shorten
    with pytest.raises(ValueError):
        TrackingMemory(0.95, 0.0)


def test_the_learners_forgetting_at_each_sample_follows_the_tracking_error(monkeypatch):
    """In the closed loop (the paper's task, realistic sensing, +2 kg at t = 3 s): the forgetting the
    learner uses at each sample is TrackingMemory's for the worse joint's |q_d - q_measured| at that
    step, recomputed here from the run's own measured states; as configured through the cold start and
    until the step, shorter after it."""
    cfg = ReproduceConfig()
    cfg.duration = 4.5
    cfg.sensing = sensing_preset("realistic")
    cfg = apply_override(cfg, 'events.payload=[{"time": 3.0, "kg": 2.0}]')
    seen = []
    orig = GFNNLearner.observe

    def observe(self, x, t):
        seen.append(self.config.forgetting)
        return orig(self, x, t)

    monkeypatch.setattr(GFNNLearner, "observe", observe)
    rec, ctrl = run(cfg)
    assert isinstance(ctrl, AFNC) and ctrl.memory is not None and ctrl.memory.error_ref == 0.02
    m = ctrl.m
    mem = TrackingMemory(ctrl.memory.base, 0.02, ctrl.gfnn_config.rls_p0)
    assert ctrl.memory.max_run == mem.max_run == 180
    xd = rec.desired[:, :m].double()
    y = rec.measured[:, 0, :m].double()
    N, L = ctrl.filter_steps, ctrl.config.learn_every
    ks = [k for k in range(rec.desired.shape[0]) if (k + 1) % L == 0 and k + 1 >= 2 * N + L]
    want = [mem.forgetting(float((xd[k] - y[k]).abs().max())) for k in ks]
    assert len(seen) == len(want)
    assert seen == pytest.approx(want, rel=1e-12, abs=0)
    step = ks.index(next(k for k in ks if k * cfg.dt >= 3.0))
    assert set(seen[:step]) == {ctrl.memory.base} and min(seen[step:]) == ctrl.memory.base ** 2
    assert rec.info["memory_shortened"] == sum(v < ctrl.memory.base for v in seen) > 0  # (the diagnostic)


def test_the_memory_is_what_recovers_the_trial_after_a_payload_step():
    """Ablation (seventh session): the paper's task under realistic sensing with +2 kg at t = 5 s. The
    trial after the step's (trial 7), worse joint: 0.038 rad with the default (measured), 0.172 with
    ``memory_error`` off. Asserted: <= 0.05 (the issue's target) against > 0.1."""
    import sensing_targets as st

    cfg = st.config(list(st.ROWS["payload"][0]))
    rec, _ = run(cfg)
    on = float(rec.trial_rmse[6, 0].max())
    rec, _ = run(apply_override(cfg, "afnc.memory_error=null"))
    off = float(rec.trial_rmse[6, 0].max())
    assert on <= 0.05 < 0.1 < off, (on, off)


def test_flush_samples_is_where_the_configured_memory_weighs_old_samples_below_the_prior():
    for base, p0 in ((0.95, 1e4), (0.99, 1e4), (0.9, 10.0), (0.95 ** 0.25, 1e6), (0.5, 2.0)):
        n = learning_rules.flush_samples(base, p0)
        assert base ** n < 1.0 / p0 * (1 + 1e-12) and base ** (n - 1) > 1.0 / p0 * (1 - 1e-12), (base, p0, n)
    assert learning_rules.flush_samples(0.95, 1e4) == 180
    assert learning_rules.flush_samples(1.0, 1e4) is None and learning_rules.flush_samples(0.95, 1.0) is None
    for bad in ((0.0, 1e4), (1.5, 1e4), (0.95, 0.0), (0.95, math.inf), (0.95, math.nan)):
        with pytest.raises(ValueError):
            learning_rules.flush_samples(*bad)


def test_one_shortening_lasts_at_most_flush_samples_then_waits_for_tracking_within_the_reference():
    mem = TrackingMemory(0.95, 0.02, 1e4)
    assert mem.max_run == 180
    mem.forgetting(0.0)  # armed
    lams = [mem.forgetting(1.0) for _ in range(400)]  # an arm that never tracks again
    assert lams[:180] == [0.95 ** learning_rules.SHORTEST] * 180  # (the average is far above 0.02 at once)
    assert lams[180:] == [0.95] * 220 and mem.shortened == 180 and not mem.armed
    # back within the reference: armed again, and the next change shortens the memory again
    for _ in range(300):
        assert mem.forgetting(0.0) == 0.95
    assert mem.armed and mem.run == 0
    assert mem.forgetting(1.0) < 0.95 and mem.shortened == 181
    # a shortening interrupted by tracking within the reference starts a new count
    mem = TrackingMemory(0.95, 0.02, 1e4)
    mem.forgetting(0.0)
    for _ in range(100):
        mem.forgetting(0.5)
    for _ in range(200):
        mem.forgetting(0.0)
    assert mem.run == 0 and all(mem.forgetting(0.5) < 0.95 for _ in range(180))
    assert mem.forgetting(0.5) == 0.95
    assert TrackingMemory(0.95, 0.02).max_run is None  # (without p0: the rule without the bound)
    mem.reset()
    assert mem.run == 0 and mem.shortened == 0


def test_the_bounded_shortening_keeps_a_heavy_arm_from_tripping_after_the_payload_step(monkeypatch):
    """Ablation (eighth session): family task 15 of seed 1 (m_e 2.91 kg, +2 kg at t = 5 s, realistic), an
    arm that settles above 0.02 rad after the step. Measured: with the bound (180 samples) trial 10's
    worse joint 0.011 rad, no supervisor trip; without it the memory stays halved from the step on (495
    samples), the learner degrades, the supervisor trips at 7.5 s and PD alone leaves trial 10 at 1.07 rad
    (so on every such task of the family: 3 of 64 of seed 1, 4 of seed 2, diverged without the bound, none
    with it; docs/sensing.md). Asserted: <= 0.05 without a trip against > 0.3 or a trip."""
    import sensing_targets as st

    from afnc_torch.studies.tasks import TaskFamily, draw_tasks, task_config

    cfg = task_config(st.config(list(st.ROWS["payload"][0])), draw_tasks(TaskFamily(), 64, 1)[15])
    rec, ctrl = run(cfg)
    on = float(rec.trial_rmse[9, 0].max())
    assert ctrl.memory.max_run == 180 and 0 < ctrl.memory.shortened
    assert ctrl.guard.trip_time is None and on <= 0.05, (on, ctrl.guard.trip_time)
    monkeypatch.setattr(learning_rules, "flush_samples", lambda base, p0: None)
    rec, ctrl = run(cfg)
    off = float(rec.trial_rmse[9, 0].max())
    assert ctrl.memory.max_run is None and ctrl.memory.shortened > 180
    assert ctrl.guard.trip_time is not None or off > 0.3, (off, ctrl.guard.trip_time)


# ---- one width shrink per filter window ----------------------------------------------------------------

def _learner(width_every: int) -> GFNNLearner:
    torch.manual_seed(0)
    cfg = GFNNConfig.stream(([-1.0, -1.0], [1.0, 1.0]), consequents="recursive", width_every=width_every,
                            e_min=1e-6, e_max=1e-6)
    lrn = GFNNLearner(GFNN(2, 1, dtype=torch.float64), cfg)
    for x in torch.rand(40, 2, dtype=torch.float64) * 2 - 1:
        lrn.observe(x, torch.sin(3 * x[:1]))
    return lrn


def test_width_every_spaces_one_rules_width_shrinks():
    lrn = _learner(1)
    assert lrn.model.num_rules >= 2
    J = 0
    w0 = lrn.model.widths[J].clone()
    assert lrn._adjust_widths(J, 0.5) and lrn._adjust_widths(J, 0.5)  # the spec's: at any sample
    assert bool((lrn.model.widths[J] < w0).any())
    lrn = _learner(1)
    lrn.config.width_every = 3
    lrn.num_seen += 3  # (past any shrink of the 40 samples)
    w0 = lrn.model.widths[J].clone()
    assert lrn._adjust_widths(J, 0.5)
    w1 = lrn.model.widths[J].clone()
    assert bool((w1 < w0).any())
    for _ in range(3):  # within 3 samples of that shrink: held
        assert not lrn._adjust_widths(J, 0.5)
        lrn.num_seen += 1
        assert torch.equal(lrn.model.widths[J], w1)
    assert lrn._adjust_widths(J, 0.5)  # 3 samples on
    assert lrn._adjust_widths(1, 0.5)  # another rule is free


def test_width_every_follows_rule_edits_and_the_state_dict():
    lrn = _learner(1)
    lrn.config.width_every = 4
    lrn.num_seen += 4
    u = lrn.model.num_rules
    lrn._adjust_widths(1, 0.5)
    assert lrn._shrunk_at[1] == lrn.num_seen and len(lrn._shrunk_at) == u
    keep = torch.ones(u, dtype=torch.bool)
    keep[0] = False
    lrn.model.remove_rules(keep.logical_not())  # rule 1 becomes rule 0: its record moves with it
    assert len(lrn._shrunk_at) == u - 1 and lrn._shrunk_at[0] == lrn.num_seen
    assert not lrn._adjust_widths(0, 0.5)
    state = lrn.state_dict()
    other = GFNNLearner(GFNN(2, 1, dtype=torch.float64), lrn.config)
    other.model.load_state_dict(lrn.model.state_dict())
    other.load_state_dict(state)
    assert other._shrunk_at == lrn._shrunk_at
    bad = dict(state, shrunk_at=state["shrunk_at"] + [0])
    with pytest.raises(ValueError, match="width edits"):
        other.load_state_dict(bad)
    with pytest.raises(ValueError, match="width_every"):
        GFNNConfig(width_every=0)


def test_the_filtered_reading_spaces_width_shrinks_by_its_window():
    cfg = ReproduceConfig()
    _, _, ctrl = build(cfg)
    N, L = ctrl.filter_steps, ctrl.config.learn_every
    assert ctrl.learner.config.width_every == math.ceil((2 * N + 1) / L) == learning_rules.width_every(N, L)
    noisy = ReproduceConfig()
    noisy.sensing = sensing_preset("realistic")
    _, _, ctrl = build(noisy)
    assert ctrl.filter_steps == 20 and ctrl.learner.config.width_every == 5
    _, _, ctrl = build(apply_override(cfg, "afnc.gfnn.width_every=1"))
    assert ctrl.learner.config.width_every == 1  # an explicit value wins
    _, _, ctrl = build(apply_override(cfg, "afnc.acceleration=plant"))
    assert ctrl.learner.config.width_every == 1  # only the filtered reading's samples overlap
    with pytest.raises(ValueError, match="memory_error"):
        AFNCConfig(memory_error=-0.1)


# ---- width shrinks on a sustained error (eighth session) ----------------------------------------------

def _stream_learner(evidence: str, forgetting: float = 0.9, noise: float = 0.1) -> tuple[GFNNLearner, list]:
    torch.manual_seed(3)
    cfg = GFNNConfig.stream(([-1.0, -1.0], [1.0, 1.0]), consequents="recursive", width_evidence=evidence,
                            e_min=0.2, e_max=0.2, forgetting=forgetting)
    lrn = GFNNLearner(GFNN(2, 1, dtype=torch.float64), cfg)
    recs = []
    for x in torch.rand(120, 2, dtype=torch.float64) * 2 - 1:
        recs.append(lrn.observe(x, torch.sin(3 * x[:1]) + noise * torch.randn(1, dtype=torch.float64)))
    return lrn, recs


def test_width_evidence_is_the_mean_square_of_the_a_priori_errors_over_the_memory():
    for lam in (0.9, 1.0):
        lrn, recs = _stream_learner("memory", lam)
        ms = None
        for r in recs[1:]:  # (the first sample made the first rule: no a-priori error of a rule base)
            a = (1.0 - lam) if lam < 1.0 else 1.0 / r.k
            ms = r.error ** 2 if ms is None else ms + a * (r.error ** 2 - ms)
        assert lrn.error_ms == pytest.approx(ms, rel=1e-12)
        # case C shrinks widths only where that mean square exceeds k_e^2 (the spec's test is per sample)
        ms, held = None, 0
        for r in recs[1:]:
            a = (1.0 - lam) if lam < 1.0 else 1.0 / r.k
            ms = r.error ** 2 if ms is None else ms + a * (r.error ** 2 - ms)
            if r.widths_changed:
                assert r.case == "C" and ms > r.k_e ** 2
            held += r.case == "C" and ms <= r.k_e ** 2 and not r.widths_changed
        if lam < 1.0:  # (this stream: 10 case-C samples, 2 of them excursions the memory holds)
            assert held > 0
    assert sum(r.widths_changed for r in _stream_learner("sample")[1]) > sum(
        r.widths_changed for r in _stream_learner("memory")[1])
    with pytest.raises(ValueError, match="width_evidence"):
        GFNNConfig(width_evidence="window")


def test_width_evidence_survives_the_state_dict_and_bad_values_are_refused():
    lrn, _ = _stream_learner("memory")
    state = lrn.state_dict()
    assert state["error_ms"] == lrn.error_ms > 0
    other = GFNNLearner(GFNN(2, 1, dtype=torch.float64), lrn.config)
    other.model.load_state_dict(lrn.model.state_dict())
    other.load_state_dict(state)
    assert other.error_ms == lrn.error_ms
    x, t = torch.tensor([0.1, -0.2], dtype=torch.float64), torch.tensor([0.5], dtype=torch.float64)
    a, b = lrn.observe(x, t), other.observe(x, t)  # the identical next step
    assert a == b and torch.equal(lrn.model.widths, other.model.widths) and other.error_ms == lrn.error_ms
    old = dict(state)
    del old["error_ms"]  # (a state written before width_evidence: no mean square recorded)
    other.load_state_dict(old)
    assert other.error_ms is None
    before = other.state_dict()
    for bad in (-1.0, math.nan, math.inf, "x", True):
        with pytest.raises(ValueError, match="error_ms"):
            other.load_state_dict(dict(state, error_ms=bad))
        assert other.error_ms is None and other.num_seen == before["num_seen"]  # (nothing changed)


def test_the_filtered_reading_shrinks_widths_on_a_sustained_error():
    _, _, ctrl = build(ReproduceConfig())
    assert ctrl.learner.config.width_evidence == "memory"
    _, _, ctrl = build(apply_override(ReproduceConfig(), "afnc.acceleration=plant"))
    assert ctrl.learner.config.width_evidence == "sample"  # (the spec's, for the other readings)
    _, _, ctrl = build(apply_override(ReproduceConfig(), "afnc.gfnn.width_evidence=sample"))
    assert ctrl.learner.config.width_evidence == "sample"  # an explicit value wins


def test_width_evidence_keeps_the_learner_stationary_under_noise():
    """Ablation (eighth session): the paper's task under x10 sensor noise for 40 trials. Measured: with
    the default (``width_evidence="memory"``) 5 rules, median width 1.27 (its value after the first
    trials), trial 40's worse joint 0.0033 rad; with the spec's per-sample test the noise's excursions
    keep narrowing rules (median width 0.30) and rules are added into the gaps (11), trial 40 at 0.0044 rad;
    run on, that learner's tracking fails (trial 56 at 0.126 rad in a 60 s run; on 16 family tasks of 40
    trials 16 / 16 against 7 / 16 meet the claims, docs/sensing.md). Asserted: at most 7 rules and trial
    40 <= 0.008 rad, against more rules or widths narrowed by a third or more (the tracking of one run at
    trial 40 is too close to compare across machines; the structure is not)."""
    import sensing_targets as st

    cfg = st.config(list(st.ROWS["noisy10"][0]) + ["duration=40"])
    out = {}
    for ev in ("memory", "sample"):
        rec, ctrl = run(apply_override(cfg, f"afnc.gfnn.width_evidence={ev}"))
        out[ev] = (float(rec.trial_rmse[-1, 0].max()), ctrl.model.num_rules,
                   float(ctrl.model.widths.median()))
    (e_on, u_on, w_on), (_e_off, u_off, w_off) = out["memory"], out["sample"]
    assert e_on <= 0.008 and u_on <= 7, out
    assert u_off > u_on or w_off < 0.67 * w_on, out
