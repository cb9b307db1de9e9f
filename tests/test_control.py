"""Controllers (eq. 11 and the baselines): the PD readings, the Lyapunov design, the W(0) policies, the
law following the learner's rule edits, and bad input."""

import math
from pathlib import Path

import pytest
import torch

from afnc_torch.control import (
    AFNC,
    AFNCConfig,
    InverseDynamicsController,
    PDController,
    RBFController,
    pd_gain_matrix,
)
from afnc_torch.control.sensor_rules import FILTER_STEPS_IDEAL
from afnc_torch.sim.experiment import (
    DEFAULT_GFNN,
    WARM_START,
    ReproduceConfig,
    apply_override,
    build,
    input_range_of,
)

K = pd_gain_matrix([25.0, 25.0], [7.0, 7.0])
M_NOM = torch.tensor([[4.54, 1.57], [1.57, 0.97]], dtype=torch.float64)
G_HAT = torch.linalg.inv(M_NOM)
RANGE = input_range_of(ReproduceConfig())


def _start(ctrl, T=20, dt=1e-3):
    times = torch.arange(T, dtype=torch.float64) * dt
    desired = torch.randn(T, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    ctrl.start(times, desired, dt)
    return desired


@pytest.mark.parametrize("pd", ["torque", "inverse_gain"])
def test_pd_readings(pd):
    ctrl = PDController(K, pd=pd, G_hat=G_HAT)
    desired = _start(ctrl)
    state = torch.tensor([[0.1, -0.2, 0.3, 0.4]], dtype=torch.float64)
    e = desired[3, :4] - state[0]
    Ke = K @ e
    expect = Ke if pd == "torque" else M_NOM @ Ke
    torch.testing.assert_close(ctrl.act(3, state)[0], expect)
    # the Lyapunov design: A = companion(K, G_hat) for torque, Lambda for inverse_gain
    A = ctrl.A
    last = -(G_HAT @ K) if pd == "torque" else -K
    torch.testing.assert_close(A[2:], last)


def test_exact_feedforward():
    ff = lambda q, qd, qdd, t: q + 2 * qd + 3 * qdd + t[:, None]  # noqa: E731
    ctrl = InverseDynamicsController(ff, K, pd="torque")
    desired = _start(ctrl)
    state = desired[5:6, :4].clone()  # on the path: only the feed-forward acts
    expect = desired[5, :2] + 2 * desired[5, 2:4] + 3 * desired[5, 4:] + 0.005
    torch.testing.assert_close(ctrl.act(5, state)[0], expect)


def test_law_in_controller_is_lyapunov_design():
    cfg = AFNCConfig(gfnn=dict(DEFAULT_GFNN))
    ctrl = AFNC(K, G_HAT, cfg, input_range=RANGE)
    res = ctrl.P @ ctrl.A + ctrl.A.T @ ctrl.P + torch.eye(4, dtype=torch.float64)
    assert float(res.abs().max()) < 1e-10
    torch.testing.assert_close(ctrl.PB, ctrl.P @ torch.cat([torch.zeros(2, 2, dtype=torch.float64), G_HAT]))


def _filtered_samples(steps: int, N: int, every: int = 10, until: int | None = None) -> int:
    """Learner samples of the "filtered" reading in ``steps`` control steps: one per ``every``-step block
    (ending at steps 9, 19, ...), the first once the reading holds its 2N residuals (block end k >= 2N),
    none from step ``until`` on."""
    end = steps if until is None else min(steps, until)
    return sum(1 for k in range(every - 1, end, every) if k >= 2 * N)


def _drive(ctrl, plant, traj, steps, dt=1e-3):
    times = torch.arange(steps, dtype=torch.float64) * dt
    q, qd, qdd = traj(times)
    ctrl.start(times, torch.cat([q, qd, qdd], -1), dt)
    state = torch.zeros(1, 4, dtype=torch.float64)
    for k in range(steps):
        tau = ctrl.act(k, state)
        qdd_a = None
        if ctrl.needs_acceleration(k):
            qdd_a = plant.acceleration(
                state[:, :2], state[:, 2:], tau, plant.disturbance_input(k * dt, state)
            )
        ctrl.update(k, state, tau, qdd_a)
        state = plant.step(state, tau, k * dt, dt)
    return state


@pytest.mark.parametrize("policy", ["on_structure_change", "every_sample", "learning_phase"])
def test_w0_policies_and_structure_following(policy):
    cfg = ReproduceConfig()
    cfg.afnc.w0_policy = policy
    cfg.afnc.learning_phase_s = 0.1
    plant, traj, ctrl = build(cfg)
    _drive(ctrl, plant, traj, 200)
    # the controller's network mirrors the learner's structure (at the last sync) and the law's state
    # has the policy network's shape
    law_state = ctrl.law.state[ctrl.policy.weight]
    assert law_state["w0"].shape == ctrl.policy.weight.shape
    assert ctrl.policy.num_rules >= 1
    w = ctrl.policy.weight.detach().flatten(0, 1).norm(dim=0)
    assert bool((w <= law_state["bound"]).all())
    # one learner sample per 10-step block, the first once the "filtered" reading (the default since
    # issue 20) holds its 2N residuals (N = 10 under the ideal sensor: steps 29, 39, ...); learning_phase
    # stops after 0.1 s
    assert ctrl.config.acceleration == "filtered" and ctrl.config.filter_steps is None
    assert ctrl.filter_steps == FILTER_STEPS_IDEAL == 10
    N = ctrl.filter_steps
    until = 100 if policy == "learning_phase" else None
    assert ctrl.learner.num_seen == _filtered_samples(200, N, until=until)
    assert ctrl.learner.num_seen == (8 if policy == "learning_phase" else 18)
    if policy == "every_sample":
        assert ctrl.syncs == ctrl.learner.num_seen


def test_finite_difference_acceleration():
    cfg = ReproduceConfig()
    cfg.afnc.acceleration = "finite_difference"
    plant, traj, ctrl = build(cfg)
    assert not ctrl.needs_acceleration(9)
    _drive(ctrl, plant, traj, 100)
    assert ctrl.learner.num_seen == 10  # one sample per block, from the previous step's state


def test_learning_and_adaptation_switches():
    cfg = ReproduceConfig()
    cfg.afnc.learn = False
    plant, traj, ctrl = build(cfg)
    _drive(ctrl, plant, traj, 50)
    assert ctrl.learner.num_seen == 0 and ctrl.policy.num_rules == 0
    cfg = ReproduceConfig()
    cfg.afnc.adapt = False
    plant, traj, ctrl = build(cfg)
    _drive(ctrl, plant, traj, 100)
    # (steps 29..99: "filtered", N = 10)
    assert int(ctrl.law_cases.sum()) == 0
    assert ctrl.learner.num_seen == _filtered_samples(100, ctrl.filter_steps) == 8


def test_rbf_grid():
    ctrl = RBFController(K, RANGE, grid=3, G_hat=G_HAT, radius=10.0)
    assert ctrl.policy.num_rules == 9
    assert ctrl.num_parameters() == 9 * 7 * 2
    torch.testing.assert_close(ctrl.law.bounds(), torch.full((2,), 10.0, dtype=torch.float64))


def test_bad_input():
    with pytest.raises(ValueError, match="non-Hurwitz"):
        PDController(pd_gain_matrix([-25.0, 25.0], [7.0, 7.0]))
    with pytest.raises(ValueError, match="non-Hurwitz"):
        PDController(pd_gain_matrix([25.0, 25.0], [-7.0, 7.0]), pd="torque")
    with pytest.raises(ValueError, match="pd reading"):
        PDController(K, pd="velocity")
    with pytest.raises(ValueError, match="invertible"):
        PDController(K, G_hat=torch.zeros(2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="G_hat"):
        PDController(K, G_hat=torch.eye(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="K must"):
        PDController(torch.zeros(2, 3, dtype=torch.float64))
    with pytest.raises(ValueError):
        pd_gain_matrix([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="desired"):
        PDController(K).start(
            torch.zeros(3, dtype=torch.float64), torch.zeros(3, 5, dtype=torch.float64), 0.1
        )
    for bad in (
        dict(pd="x"),
        dict(w0_policy="x"),
        dict(acceleration="x"),
        dict(kappa=0.0),
        dict(margin=0.5),
        dict(kappa=math.nan),
        dict(update_every=0),
        dict(order=2),
        dict(gfnn={"bogus": 1}),
        dict(warm_p0=0.0),
        dict(warm_p0=-1.0),
        dict(warm_p0=math.nan),
    ):
        with pytest.raises(ValueError):
            AFNCConfig(**bad)
    with pytest.raises(TypeError):
        AFNCConfig(learn="yes")
    with pytest.raises(TypeError):
        AFNCConfig(gfnn=[1])
    with pytest.raises(TypeError):
        AFNC(K, G_HAT, config={"kappa": 1.0}, input_range=RANGE)
    with pytest.raises(ValueError, match="input_range"):
        AFNC(K, G_HAT, AFNCConfig())
    ctrl = AFNC(K, G_HAT, AFNCConfig(gfnn=dict(DEFAULT_GFNN)), input_range=RANGE)
    _start(ctrl)
    with pytest.raises(ValueError, match="one plant"):
        ctrl.act(0, torch.zeros(2, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="acceleration"):
        ctrl.update(9, torch.zeros(1, 4, dtype=torch.float64), torch.zeros(1, 2, dtype=torch.float64), None)
    with pytest.raises(ValueError, match="Q must"):
        RBFController(K, RANGE, Q=torch.eye(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="positive definite"):
        RBFController(K, RANGE, Q=-torch.eye(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="update_every"):
        RBFController(K, RANGE, update_every=0)
    with pytest.raises(ValueError, match="grid"):
        RBFController(K, RANGE, grid=1)
    with pytest.raises(ValueError, match="radius"):
        RBFController(K, RANGE, radius=0.0)
    with pytest.raises(ValueError, match="GFNN"):
        AFNC(K, G_HAT, AFNCConfig(gfnn=dict(DEFAULT_GFNN)), input_range=RANGE, model=torch.nn.Linear(2, 2))


def test_model_reading_is_computed_torque():
    """pd="model" evaluates the inverse model at (z, z_d'' + K e), eq. (7): with the exact model the
    error obeys e'' + K1 e' + K2 e = 0, so trial 3 is at the ZOH floor."""
    cfg = ReproduceConfig(duration=3.0)
    cfg.afnc.pd = "model"
    from afnc_torch.sim.experiment import run

    rec, _ = run(cfg, "pd_exact_ff")
    assert float(rec.trial_rmse[2, 0].max()) < 0.01


# ---------------------------------------------------------------------------------------------- warm start
SHIPPED = Path(__file__).resolve().parents[1] / "models" / "two_link_inverse"


@pytest.fixture(scope="module")
def shipped():
    from afnc_torch.checkpoints import load_model

    return load_model(SHIPPED, dtype=torch.float64)[0]


def _warm_config(**kw):
    cfg = ReproduceConfig(**kw)
    for s in WARM_START:
        cfg = apply_override(cfg, s)
    return cfg


def test_warm_p0_sets_the_loaded_rules_covariance(shipped):
    """The learner's RLS covariance of the loaded rules: warm_p0 * I when set, else rls_p0 * I (a new
    rule's, the cold learner's); the learner's network holds the loaded model."""
    M = shipped.num_rules * shipped.num_terms
    for warm_p0, expect in ((None, DEFAULT_GFNN["rls_p0"]), (0.03, 0.03)):
        ctrl = AFNC(K, G_HAT, AFNCConfig(gfnn=dict(DEFAULT_GFNN), warm_p0=warm_p0), input_range=RANGE,
                    model=shipped)
        torch.testing.assert_close(ctrl.learner.P, expect * torch.eye(M, dtype=torch.float64))
        torch.testing.assert_close(ctrl.model.weight, shipped.weight)
        torch.testing.assert_close(ctrl.policy.weight, shipped.weight)
    # a cold start has no loaded rules: warm_p0 changes nothing
    ctrl = AFNC(K, G_HAT, AFNCConfig(gfnn=dict(DEFAULT_GFNN), warm_p0=0.03), input_range=RANGE)
    assert ctrl.learner.P.shape == (0, 0)


def test_warm_start_keeps_and_refines_the_loaded_model(shipped):
    """`afnc reproduce --init`'s settings (WARM_START: the loaded model as the whole inverse map, the
    learner continuing as in the cold start), learning on: the loaded rules stay within the budget
    max(max_rules, loaded rules), the learner refines W from every sample and the controller follows it,
    and the arm tracks far better than under the PD-like term alone (measured, trial 2: 0.073 / 0.050 rad
    against 0.64 / 0.57; trial 3 0.0041 / 0.0029 over the 10 s run)."""
    from afnc_torch.sim.experiment import run

    cfg = _warm_config(duration=2.0)
    assert cfg.afnc.prior is None and cfg.afnc.sample_at == ReproduceConfig().afnc.sample_at
    warm, ctrl = run(cfg, model=shipped)
    pd_alone, _ = run(ReproduceConfig(duration=2.0, controller="pd"))
    u = shipped.num_rules
    budget = max(cfg.afnc.gfnn["max_rules"], u)
    assert int(warm.rules[0]) == u and int(warm.rules.max()) <= budget
    # every sample re-taken; none in the first 2N = 20 steps of the "filtered" reading (issue 20)
    assert ctrl.learner.num_seen == _filtered_samples(2000, ctrl.filter_steps) == 198
    assert ctrl.syncs == ctrl.learner.num_seen
    assert not torch.equal(ctrl.model.weight, shipped.weight)  # refined
    assert bool((warm.trial_rmse[1, 0] < 0.3 * pd_alone.trial_rmse[1, 0]).all())
    assert float(warm.trial_rmse[1, 0].max()) < 0.15


def test_warm_start_from_a_learner_state(shipped):
    """A saved learner state (a .pt resume file) continues: its covariance and sample count as saved, the
    most recent samples of its window (in order) re-packed into this learner's window."""
    from afnc_torch.learning import GFNNConfig, GFNNLearner

    g = torch.Generator().manual_seed(3)
    cfg = dict(DEFAULT_GFNN, input_range=RANGE, window=5)
    net = shipped.__class__(6, 2, dtype=torch.float64)
    net.load_state_dict(shipped.state_dict())
    saved = GFNNLearner(net, GFNNConfig.from_dict(cfg))
    lo, hi = torch.tensor(RANGE[0], dtype=torch.float64), torch.tensor(RANGE[1], dtype=torch.float64)
    X = lo + (hi - lo) * torch.rand(8, 6, generator=g, dtype=torch.float64)  # 8 samples: the ring wraps
    T = 10 * torch.randn(8, 2, generator=g, dtype=torch.float64)
    for x, t in zip(X, T):
        saved.observe(x, t)
    state = saved.state_dict()
    acfg = AFNCConfig(gfnn=dict(DEFAULT_GFNN, window=3, k_err=0.0, k_w=1.0), warm_p0=0.03)
    ctrl = AFNC(K, G_HAT, acfg, input_range=RANGE, model=net, learner_state=state)
    own = ctrl.learner.state_dict()
    torch.testing.assert_close(own["P"], saved.P)
    assert own["num_seen"] == 8 and own["count"] == 3
    torch.testing.assert_close(own["data_x"], X[5:])
    torch.testing.assert_close(own["data_t"], T[5:])
    # a larger window keeps all five of the saved window's samples, oldest first
    acfg = AFNCConfig(gfnn=dict(DEFAULT_GFNN, window=10, k_err=0.0, k_w=1.0))
    own = AFNC(K, G_HAT, acfg, input_range=RANGE, model=net, learner_state=state).learner.state_dict()
    assert own["count"] == 5 and own["pos"] == 5
    torch.testing.assert_close(own["data_x"][:5], X[3:])
    # bad input: no model, not a state, samples of another width, a covariance of another size
    with pytest.raises(ValueError, match="needs the model"):
        AFNC(K, G_HAT, acfg, input_range=RANGE, learner_state=state)
    with pytest.raises(ValueError, match="not a GFNNLearner state"):
        AFNC(K, G_HAT, acfg, input_range=RANGE, model=net, learner_state={"P": None})
    with pytest.raises(ValueError, match="samples of shape"):
        AFNC(K, G_HAT, acfg, input_range=RANGE, model=net,
             learner_state=dict(state, data_x=state["data_x"][:, :5]))
    with pytest.raises(ValueError, match="count"):
        AFNC(K, G_HAT, acfg, input_range=RANGE, model=net, learner_state=dict(state, count=9))
    with pytest.raises(ValueError, match="covariance"):
        AFNC(K, G_HAT, acfg, input_range=RANGE, model=net, learner_state=dict(state, P=state["P"][:7, :7]))
    batch = AFNCConfig(gfnn=dict(DEFAULT_GFNN, consequents="batch"))
    with pytest.raises(ValueError, match="recursive"):
        AFNC(K, G_HAT, batch, input_range=RANGE, model=net, learner_state=state)


def test_an_adopted_full_window_takes_the_next_sample_in_place_of_the_oldest(shipped):
    """A saved window re-packed into a smaller one fills it: the ring's next slot is then the oldest
    sample's (slot 0), so the next sample replaces it and the window holds the last ``window`` samples in
    arrival order (oldest at ``pos``, newest at ``pos - 1``)."""
    from afnc_torch.learning import GFNNConfig, GFNNLearner

    g = torch.Generator().manual_seed(4)
    net = shipped.__class__(6, 2, dtype=torch.float64)
    net.load_state_dict(shipped.state_dict())
    saved = GFNNLearner(net, GFNNConfig.from_dict(dict(DEFAULT_GFNN, input_range=RANGE, window=5)))
    lo, hi = torch.tensor(RANGE[0], dtype=torch.float64), torch.tensor(RANGE[1], dtype=torch.float64)
    X = lo + (hi - lo) * torch.rand(9, 6, generator=g, dtype=torch.float64)
    T = 10 * torch.randn(9, 2, generator=g, dtype=torch.float64)
    for x, t in zip(X[:8], T[:8]):
        saved.observe(x, t)
    acfg = AFNCConfig(gfnn=dict(DEFAULT_GFNN, window=3, k_err=0.0, k_w=1.0))
    learner = AFNC(K, G_HAT, acfg, input_range=RANGE, model=net, learner_state=saved.state_dict()).learner
    learner.observe(X[8], T[8])
    own = learner.state_dict()
    assert own["count"] == 3 and own["num_seen"] == 9
    order = (own["pos"] + torch.arange(3)) % 3  # oldest first
    torch.testing.assert_close(own["data_x"][order], X[6:9], rtol=0, atol=0)
    torch.testing.assert_close(own["data_t"][order], T[6:9], rtol=0, atol=0)


@pytest.mark.parametrize("acceleration", ["filtered", "plant"])
def test_learn_gate_learns_only_below_the_gate(acceleration):
    """``learn_gate``: the learner takes the sample of a learning step only while max |e| of the joint
    positions is below the gate (here 0.3 rad; an error of 0.1 rad on the first half of the steps, 0.5 rad
    on the second): the samples taken are those of the ungated controller's learning steps in the first
    half, and none after. Both readings: the "filtered" one gates in ``_filtered_sample``, the plant's
    acceleration in ``update``'s tensor step."""
    from afnc_torch.sim.simulate import desired_signals
    from afnc_torch.trajectories import EllipseTrajectory

    steps = 200
    taken = {}
    for gate in ("inf", "0.3"):
        cfg = apply_override(ReproduceConfig(), f"afnc.learn_gate={gate}")
        cfg = apply_override(cfg, f"afnc.acceleration={acceleration}")
        _, _, ctrl = build(cfg)
        times = torch.arange(steps, dtype=torch.float64) * cfg.dt
        desired = desired_signals(EllipseTrajectory(), times)
        ctrl.start(times, desired, cfg.dt)
        seen = []
        for k in range(steps):
            off = 0.1 if k < steps // 2 else 0.5
            state = desired[k:k + 1, :4] + torch.tensor([[off, -off, 0.0, 0.0]], dtype=torch.float64)
            tau = ctrl.act(k, state)
            n = ctrl.learner.num_seen
            ctrl.update(k, state, tau, desired[k:k + 1, 4:])
            if ctrl.learner.num_seen > n:
                seen.append(k)
        taken[gate] = seen
    assert len(taken["inf"]) >= 10 and {k >= steps // 2 for k in taken["inf"]} == {False, True}
    assert taken["0.3"] == [k for k in taken["inf"] if k < steps // 2]


@pytest.mark.parametrize("path", ["tensor", "float"])
def test_feedforward_is_eq_11_at_every_step_and_follows_rule_edits(path):
    """tau = W^T Phi(z_bar_d) + G_hat^-1 K e at every step, from the cached block regressor, also after the
    rules are edited in place (the cache must notice) and after a new W(0) is copied in."""
    ctrl = RBFController(K, RANGE, G_hat=G_HAT, kappa=1.0)
    with torch.no_grad():
        ctrl.policy.weight.normal_(generator=torch.Generator().manual_seed(3))
    desired = _start(ctrl, T=600)
    state = torch.tensor([[0.1, -0.2, 0.3, 0.4]], dtype=torch.float64)

    def expect(k):
        e = desired[k, :4] - state[0]
        return ctrl.policy(desired[k:k + 1])[0] + M_NOM @ (K @ e)

    def act(k):
        if path == "float":
            return torch.tensor(ctrl.act_float(k, state[0].tolist()), dtype=torch.float64)
        return ctrl.act(k, state)[0]

    for k in (0, 5, 9):
        torch.testing.assert_close(act(k), expect(k))
    with torch.no_grad():
        ctrl.policy.centers.add_(0.25)  # an in-place edit of the rules
    torch.testing.assert_close(act(10), expect(10))
    torch.testing.assert_close(act(251), expect(251))  # beyond the first cached chunks
    other = RBFController(K, RANGE, G_hat=G_HAT, grid=3)
    ctrl.policy.copy_from(other.policy)  # new tensors, another rule count (seen from the next block on)
    assert ctrl.policy.num_rules == 9
    torch.testing.assert_close(act(275), expect(275))


# ------------------------------------------------ issue 11: the nominal prior, samples on the path
def _nominal():
    from afnc_torch.plants import TwoLinkArm

    return TwoLinkArm().inverse_dynamics


def _recording_afnc(prior, sample_at):
    """An AFNC whose learner records what it is given (the controller's map from measurement to sample)."""
    cfg = AFNCConfig(prior=prior, sample_at=sample_at, learn_every=10, update_every=10,
                     gfnn=dict(DEFAULT_GFNN))
    ctrl = AFNC(K, G_HAT, cfg, input_range=RANGE, nominal=_nominal())
    seen = []
    observe = ctrl.learner.observe

    def spy(x, t):
        seen.append((x.clone(), t.clone()))
        return observe(x, t)

    ctrl.learner.observe = spy
    return ctrl, seen


@pytest.mark.parametrize("prior", [None, "nominal"])
@pytest.mark.parametrize("sample_at", ["actual", "desired"])
def test_learner_sample_is_the_documented_map(prior, sample_at):
    """The learner's sample at a learning step k, from its definition (AFNCConfig.prior / sample_at),
    computed here with the URDF arm's inverse dynamics independently of the controller:
    actual: (z_bar, u [- tau_nom(z_bar)]); desired: (z_bar_d(k), u + tau_nom(z_bar_d) - tau_nom(z_bar)
    [- tau_nom(z_bar_d)])."""
    ctrl, seen = _recording_afnc(prior, sample_at)
    desired = _start(ctrl, T=40)
    tau_nom = _nominal()
    state = torch.tensor([[0.1, -0.2, 0.3, 0.4]], dtype=torch.float64)
    u = torch.tensor([[12.0, -3.0]], dtype=torch.float64)
    qdd = torch.tensor([1.5, -0.5], dtype=torch.float64)
    k = 9  # the first block's end and a learning step
    ctrl.act(k - 9, state)
    ctrl.update(k, state, u, qdd)
    (x, t), = seen
    z = torch.cat([state[0], qdd])
    nom_z = tau_nom(z[None, :2], z[None, 2:4], z[None, 4:])[0]
    nom_d = tau_nom(desired[k:k + 1, :2], desired[k:k + 1, 2:4], desired[k:k + 1, 4:])[0]
    want_x = z if sample_at == "actual" else desired[k]
    want_t = u[0].clone()
    if sample_at == "desired":
        want_t = want_t + nom_d - nom_z
        if prior == "nominal":
            want_t = want_t - nom_d
    elif prior == "nominal":
        want_t = want_t - nom_z
    torch.testing.assert_close(x, want_x, rtol=0, atol=0)
    torch.testing.assert_close(t, want_t, rtol=1e-14, atol=1e-12)


@pytest.mark.parametrize("path", ["tensor", "float"])
def test_prior_feedforward_is_nominal_plus_saturated_network(path):
    """With prior="nominal": tau = tau_nom(z_bar_d) + sat(W^T Phi(z_bar_d)) + G_hat^-1 K e; the saturation
    (ff_limit * tau_bar) bounds the learned term only."""
    cfg = AFNCConfig(prior="nominal", sample_at="desired", gfnn=dict(DEFAULT_GFNN))
    limit = torch.tensor([3.0, 2.0], dtype=torch.float64)
    ctrl = AFNC(K, G_HAT, cfg, input_range=RANGE, nominal=_nominal(),
                torque_scale=(limit / cfg.ff_limit).tolist())
    ctrl.learner.observe(torch.zeros(6, dtype=torch.float64), torch.tensor([40.0, -1.0], dtype=torch.float64))
    ctrl._sync_policy()
    assert ctrl.policy.num_rules == 1
    desired = _start(ctrl, T=30)
    state = torch.tensor([[0.1, -0.2, 0.3, 0.4]], dtype=torch.float64)
    nom = _nominal()(desired[:, :2], desired[:, 2:4], desired[:, 4:])
    for k in (0, 3, 12, 29):
        net = torch.maximum(torch.minimum(ctrl.policy(desired[k:k + 1])[0].detach(), limit), -limit)
        want = nom[k] + net + M_NOM @ (K @ (desired[k, :4] - state[0]))
        got = (torch.tensor(ctrl.act_float(k, state[0].tolist()), dtype=torch.float64) if path == "float"
               else ctrl.act(k, state)[0])
        torch.testing.assert_close(got, want, rtol=1e-13, atol=1e-10)
    assert float(ctrl.policy(desired).detach().abs().amax()) > 3.0  # the saturation did act


def test_prior_and_sample_at_bad_input():
    with pytest.raises(ValueError, match="prior"):
        AFNCConfig(prior="exact")
    with pytest.raises(ValueError, match="sample_at"):
        AFNCConfig(sample_at="both")
    for kw in (dict(prior="nominal"), dict(sample_at="desired")):
        with pytest.raises(ValueError, match="nominal="):
            AFNC(K, G_HAT, AFNCConfig(gfnn=dict(DEFAULT_GFNN), **kw), input_range=RANGE)
    with pytest.raises(ValueError, match="unknown"):
        apply_override(ReproduceConfig(), "afnc.prior=true_plant")


def test_model_gate_follows_its_definition_at_every_sample():
    """AFNCConfig.model_gate, recomputed here from the learner's records: E_model and E_zero are exponential
    averages (the learner's forgetting) of the a-priori squared error and of the squared target; at a
    structure edit both restart from the new model's squared residual on the window (the network's own
    forward on the stored samples) and the window's squared target, averaged with weights lam^age;
    open iff E_model <= E_zero.
    A sabotaged refit (noise) must close it; while closed the torque is PD's alone."""
    from afnc_torch.sim.simulate import simulate

    # (the plant's-acceleration reading, whose samples pass through _observe, spied below; the gate's
    # arithmetic after a sample, _after_sample, is the same for the "filtered" reading)
    cfg = apply_override(ReproduceConfig(duration=0.8), "afnc.model_gate=true")
    cfg = apply_override(cfg, "afnc.acceleration=plant")
    plant, traj, ctrl = build(cfg)
    lam = ctrl.learner.config.forgetting
    learner = ctrl.learner
    gen = torch.Generator().manual_seed(0)
    refit = learner._refit_window
    edits = [0]

    def noisy_refit():  # the third edit's refit is replaced by noise
        refit()
        edits[0] += 1
        if edits[0] == 3:
            with torch.no_grad():
                learner.model.weight.copy_(torch.randn(learner.model.weight.shape, generator=gen,
                                                       dtype=torch.float64) * 1e3)

    learner._refit_window = noisy_refit
    observe, log = learner.observe, []

    def spy(x, t):
        rec = observe(x, t)
        X, T = learner.window_data()
        with torch.no_grad():
            res = T - learner.model(X)
        # arrival order of the ring's slots: the newest at pos - 1
        age = torch.tensor([(learner._pos - 1 - i) % learner.config.window for i in range(T.shape[0])],
                           dtype=torch.float64)
        w = lam ** age / (lam ** age).sum()
        edited = rec.structure_changed and learner.model.num_rules > 0
        log.append((rec.error, float(t.square().mean()), edited, float((w[:, None] * res.square()).sum() / 2),
                    float((w[:, None] * T.square()).sum() / 2)))
        return rec

    learner.observe = spy
    opened = []
    inner = ctrl._observe

    def after(*a):
        inner(*a)
        opened.append(ctrl._gate_open)
        averages.append((ctrl._e_model, ctrl._e_zero))

    averages = []
    ctrl._observe = after
    simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
    e_model = e_zero = 0.0
    want, clear = [], []
    for i, (err, t2, edited, w_res, w_t2) in enumerate(log):
        if edited:
            e_model, e_zero = w_res, w_t2
        else:
            e_model, e_zero = lam * e_model + (1 - lam) * err ** 2, lam * e_zero + (1 - lam) * t2
        # the averages themselves, not only the flag (measured: within 2e-14 relative of the recomputation;
        # the window sums are computed two ways)
        assert averages[i] == pytest.approx((e_model, e_zero), rel=1e-10, abs=0), (i, edited)
        want.append(e_model <= e_zero)
        # (the two computations of the window's residual differ by rounding: a sample within 1e-9 of a
        # tie may fall either way on another machine; measured here: none)
        clear.append(abs(e_model - e_zero) > 1e-9 * max(e_model, e_zero))
    assert len(want) == 80 and sum(clear) >= 78
    assert [o for o, c in zip(opened, clear) if c] == [w for w, c in zip(want, clear) if c]
    assert edits[0] >= 3 and not all(want) and ctrl.gated_samples == want.count(False)
    # closed: the block's feed-forward is off, the prior's too (PD alone); open: prior + network
    ctrl._gate_open = False
    ctrl._block(500)
    assert bool((ctrl._ff == 0).all())
    ctrl._gate_open = True
    ctrl._block(500)
    assert not bool((ctrl._ff == 0).any())


def test_recommended_config_is_the_reproduce_config_and_its_docstring_lists_the_fields_that_differ():
    """``AFNCConfig.recommended()`` is ``ReproduceConfig().afnc`` (a fresh ``gfnn`` dict each call), and the
    fields its docstring lists (``* ``name`` = ...``) are exactly those that differ from ``AFNCConfig()``."""
    import dataclasses
    import re

    from afnc_torch.control import DEFAULT_GFNN as CONTROL_GFNN

    rec = AFNCConfig.recommended()
    assert rec == ReproduceConfig().afnc
    assert CONTROL_GFNN is DEFAULT_GFNN and rec.gfnn == DEFAULT_GFNN and rec.gfnn is not DEFAULT_GFNN
    assert AFNCConfig.recommended().gfnn is not rec.gfnn
    plain = AFNCConfig()
    differ = {f.name for f in dataclasses.fields(AFNCConfig)
              if getattr(rec, f.name) != getattr(plain, f.name)}
    listed = set(re.findall(r"^\s*\* ``(\w+)`` = ", AFNCConfig.recommended.__doc__, flags=re.M))
    assert listed == differ
    assert differ == {"kappa", "w0_policy", "sample_at", "model_gate", "acceleration", "gfnn",
                      "memory_period", "memory_error"}


def test_memory_period_scales_the_learners_forgetting_with_the_path():
    """memory_period T_ref: the learner forgets lambda^(T_ref / T) per sample on a path of period T (the
    same share of the path in memory), exactly lambda at T = T_ref, lambda whatever T without it."""
    lam = DEFAULT_GFNN["forgetting"]
    for mp, period, want in ((1.0, 1.0, lam), (1.0, 2.0, lam ** 0.5), (1.0, 0.5, lam ** 2.0),
                             (2.0, 1.0, lam ** 2.0), (None, 2.0, lam)):
        cfg = AFNCConfig(gfnn=dict(DEFAULT_GFNN), memory_period=mp)
        ctrl = AFNC(K, G_HAT, cfg, input_range=RANGE, period=period)
        assert ctrl.learner.config.forgetting == want
        # a sample of age a weighs lam^a: after one period's samples the weight is the same for any period
        samples = round(period / (cfg.learn_every * 1e-3))
        if mp is not None:
            per_period = ctrl.learner.config.forgetting ** samples
            assert per_period == pytest.approx(lam ** round(mp / 0.01), rel=1e-9)
    assert AFNC(K, G_HAT, AFNCConfig(gfnn=dict(DEFAULT_GFNN), memory_period=1.0),
                input_range=RANGE).learner.config.forgetting == lam  # no period: no scaling
    assert AFNCConfig.recommended().memory_period == 1.0  # (the default again: docs/robots.md, sixth session)
    for bad in (0.0, -1.0, math.inf, math.nan, True, "1"):
        with pytest.raises(ValueError, match="memory_period must be null or a positive finite") as e:
            AFNCConfig(memory_period=bad)
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="period must be a positive finite number"):
        AFNC(K, G_HAT, AFNCConfig(gfnn=dict(DEFAULT_GFNN)), input_range=RANGE, period=0.0)


def test_every_sample_skips_only_the_law_steps_its_samples_overwrite():
    """Under ``w0_policy="every_sample"`` a block whose learner sample follows takes no law step: the
    sample re-takes W(0) from the learner before any torque reads the policy, so the step would be
    overwritten unread. Checked three ways: (1) at a sampled block end, a law step taken first leaves the
    policy's weights after the sample bit for bit as without it (though the step itself moved them); (2)
    the default run equals the law-off run bit for bit and records no law case; (3) with a sample every
    other block (``learn_every=20``) the law steps in the blocks without one, and the run differs from the
    law-off run (the skip is not a law switched off)."""
    cfg = ReproduceConfig()
    runs = []
    for extra in (False, True):
        plant, traj, ctrl = build(cfg)
        steps = 300
        times = torch.arange(steps, dtype=torch.float64) * 1e-3
        q, qd, qdd = traj(times)
        ctrl.start(times, torch.cat([q, qd, qdd], -1), 1e-3)
        state = torch.zeros(1, 4, dtype=torch.float64)
        for k in range(steps):
            tau = ctrl.act(k, state)
            if extra and k == steps - 1:  # a sampled block end (samples at 49, 59, ...): step the law first
                before = ctrl.policy.weight.detach().clone()
                counts = ctrl.law_cases.clone()
                ctrl._adapt_block(k)
                assert not torch.equal(before, ctrl.policy.weight.detach())  # the step moved W
                assert int((ctrl.law_cases - counts).sum()) == ctrl.m
            n_seen = ctrl.learner.num_seen
            ctrl.update(k, state, tau, None)
            state = plant.step(state, tau, k * 1e-3, 1e-3)
        assert ctrl.learner.num_seen == n_seen + 1  # (the last block end took a sample)
        runs.append((ctrl.policy.weight.detach().clone(), int(ctrl.law_cases.sum()), state))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][2], runs[1][2])
    assert runs[0][1] == 0 and runs[1][1] == ctrl.m

    from afnc_torch.sim.simulate import simulate

    def run(*sets):
        c = ReproduceConfig()
        for s in ("duration=1.0",) + sets:
            c = apply_override(c, s)
        plant, traj, ctrl = build(c)
        return simulate(plant, ctrl, traj, c.duration, c.dt), ctrl

    (on, c_on), (off, _) = run(), run("afnc.adapt=false")
    assert torch.equal(on.state, off.state) and int(c_on.law_cases.sum()) == 0
    assert bool((on.law_case == -1).all())
    (on20, c20), (off20, _) = run("afnc.learn_every=20"), run("afnc.learn_every=20", "afnc.adapt=false")
    assert int(c20.law_cases.sum()) > 0 and not torch.equal(on20.state, off20.state)
