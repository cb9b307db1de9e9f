"""The closed loop: metrics against a direct computation, a 2 s loop whose error falls, determinism,
the projection bound along a run, and bad input."""

import math

import pytest
import torch

from afnc_torch.control import AFNC, AFNCConfig, InverseDynamicsController, PDController, pd_gain_matrix
from afnc_torch.network.gfnn import GFNN
from afnc_torch.plants import TwoLinkArm
from afnc_torch.sim.experiment import DEFAULT_GFNN, ReproduceConfig, build, input_range_of
from afnc_torch.sim.simulate import simulate, trial_metrics
from afnc_torch.trajectories import Disturbance, EllipseTrajectory

K = pd_gain_matrix([25.0, 25.0], [7.0, 7.0])


def _arm():
    return TwoLinkArm(disturbance=Disturbance()), EllipseTrajectory()


def test_trial_metrics_direct():
    times = torch.arange(250, dtype=torch.float64) * 0.01
    err = torch.randn(250, 1, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    rmse, emax = trial_metrics(times, err, 2, 1.0)
    assert rmse.shape == (3, 1, 2)  # two full trials and a half one
    torch.testing.assert_close(rmse[1, 0], err[100:200, 0, :2].pow(2).mean(0).sqrt())
    torch.testing.assert_close(emax[2, 0], err[200:, 0, :2].abs().amax(0))
    with pytest.raises(ValueError):
        trial_metrics(times, err, 2, 0.0)


def test_pd_alone_matches_the_numbers_of_the_issue():
    plant, traj = _arm()
    ctrl = PDController(K, pd="torque")
    rec = simulate(plant, ctrl, traj, 3.0, 1e-3)
    # "PD alone stays near 0.69 / 0.30 rad per trial"
    assert abs(float(rec.trial_rmse[2, 0, 0]) - 0.69) < 0.06
    assert abs(float(rec.trial_rmse[2, 0, 1]) - 0.30) < 0.05
    assert rec.state.shape == (3000, 1, 4) and rec.torque.shape == (3000, 1, 2)
    torch.testing.assert_close(rec.error, rec.desired[:, None, :4] - rec.state)


def _path_model(plant, traj, rules=6):
    """Six rules on the desired path holding the least-squares inverse model (the spec's idealised test)."""
    cfg = ReproduceConfig()
    lo, hi = input_range_of(cfg)
    net = GFNN(6, 2, dtype=torch.float64)
    net.set_input_range(lo, hi)
    t = torch.arange(rules, dtype=torch.float64) / rules
    q, qd, qdd = traj(t)
    c = net.scale_input(torch.cat([q, qd, qdd], -1))
    spacing = float((c[1] - c[0]).norm())  # neighbours meet at phi = 1/2
    net.add_rules(c, torch.full_like(c, spacing / (2 * math.sqrt(math.log(2)))))
    ts = torch.arange(500, dtype=torch.float64) / 500
    q, qd, qdd = traj(ts)
    X = torch.cat([q, qd, qdd], -1)
    Y = plant.inverse_dynamics(q, qd, qdd, plant.disturbance(ts))
    W = torch.linalg.lstsq(net.regressor(X).detach(), Y, driver="gelsd").solution  # rank-deficient on a path
    with torch.no_grad():
        net.weight.copy_(W.view(rules, 7, 2))
    return net


def test_short_closed_loop_error_falls():
    plant, traj = _arm()
    net = _path_model(plant, traj)
    # warm start (the spec's idealised W(0)), adaptation on, structure learning off: see docs/reproduce.md
    # for why online learning from zero does not reach this
    cfg = AFNCConfig(kappa=10.0, learn=False, gfnn=dict(DEFAULT_GFNN))
    G_hat = torch.linalg.inv(
        TwoLinkArm().mass_matrix(torch.tensor([[0.0, math.pi / 2]], dtype=torch.float64))[0]
    )
    ctrl = AFNC(K, G_hat, cfg, input_range=input_range_of(ReproduceConfig()), model=net)
    rec = simulate(plant, ctrl, traj, 2.0, 1e-3)
    r = rec.trial_rmse[:, 0]
    assert bool((r[1] < 0.5 * r[0]).all()), r
    assert bool((r[1] < 0.15).all()), r
    assert rec.max_norm_ratio() <= 1.0
    assert rec.rules.shape[0] == 200 and int(rec.rules[-1]) == 6
    assert int(rec.info["law_cases"].sum()) == 400  # 200 law steps x 2 outputs


def test_exact_feedforward_tracks_and_is_deterministic():
    plant, traj = _arm()
    dist = Disturbance()
    ctrl = InverseDynamicsController(
        lambda q, qd, qdd, t: plant.inverse_dynamics(q, qd, qdd, dist(t)),
        K,
        pd="inverse_gain",
        G_hat=torch.linalg.inv(plant.mass_matrix(torch.tensor([[0, 1.5708]], dtype=torch.float64))[0]),
    )
    r1 = simulate(plant, ctrl, traj, 2.0, 1e-3)
    r2 = simulate(plant, ctrl, traj, 2.0, 1e-3)
    torch.testing.assert_close(r1.state, r2.state, rtol=0, atol=0)
    assert float(r1.trial_rmse[1, 0].max()) < 0.1


def test_projection_bound_along_the_default_run():
    cfg = ReproduceConfig(duration=1.0)
    plant, traj, ctrl = build(cfg)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt)
    assert rec.max_norm_ratio() <= 1.0
    assert bool((rec.w_norm <= rec.bound).all())
    # the per-block case series adds up to the controller's totals
    assert rec.law_case.shape == (100, 2)
    for c in range(4):
        assert (rec.law_case == c).sum(0).tolist() == rec.info["law_cases"][c].tolist()
    learner = rec.info["learner_cases"]
    assert sum(rec.learner_case.count(c) for c in "ABCD") == sum(learner[c] for c in "ABCD")
    # the "filtered" reading's first sample once it holds 2N residuals (N = 10 under the ideal sensor):
    # the block ending at step 29
    assert ctrl.filter_steps == 10
    assert rec.learner_case[:2] == [""] * 2 and rec.learner_case[2] == "first"


def test_bad_input():
    plant, traj = _arm()
    ctrl = PDController(K)
    with pytest.raises(ValueError, match="NaN"):
        simulate(
            plant, ctrl, traj, 1.0, 1e-3, initial_state=torch.full((1, 4), float("nan"), dtype=torch.float64)
        )
    with pytest.raises(ValueError, match="initial_state"):
        simulate(plant, ctrl, traj, 1.0, 1e-3, initial_state=torch.zeros(1, 3, dtype=torch.float64))
    for d, dt in ((0.0, 1e-3), (1.0, -1e-3), (float("inf"), 1e-3), (1.0, float("nan"))):
        with pytest.raises(ValueError):
            simulate(plant, ctrl, traj, d, dt)
    with pytest.raises(ValueError, match="shorter"):
        simulate(plant, ctrl, traj, 1e-4, 1e-3)
    with pytest.raises(TypeError):
        simulate(plant, object(), traj, 1.0, 1e-3)
    with pytest.raises(TypeError):
        simulate(plant, ctrl, lambda t: t, 1.0, 1e-3)


def test_divergence_is_recorded():
    plant, traj = _arm()
    K_bad = pd_gain_matrix([25.0, 25.0], [7.0, 7.0])
    ctrl = PDController(K_bad, pd="torque")
    ctrl.pd_gain_T.mul_(-50.0)  # a destabilising gain sneaked past the constructor's check
    rec = simulate(plant, ctrl, traj, 5.0, 1e-3)
    assert rec.diverged_at is not None and rec.steps < 5000


# ---- the single-plant float path equals the tensor path ----
EPS = torch.finfo(torch.float64).eps


def _sum_bound(terms: torch.Tensor) -> torch.Tensor:
    """Rounding bound of a sum of products computed in two orders (a dot product of n terms, with or
    without FMA, plus one addition): 2 (n + 2) eps sum |terms| over the last dimension."""
    return 2 * (terms.shape[-1] + 2) * EPS * terms.abs().sum(-1)


@pytest.mark.parametrize("name", ["pd", "pd_exact_ff", "rbf_grid", "afnc"])
def test_act_float_equals_act_at_every_step(name):
    """The per-step map, on the same inputs: at every step of a tensor-path run, ``act_float`` on the
    controller's current state and the plant state gives the torque of ``act`` to a few ulp of its
    summands (the PD dot product in another order), and for the adaptive controllers the row
    e^T P b_i it stores for the law equals the tensor path's (the law then runs on the tensor path's rows,
    so the run itself stays the tensor path's)."""
    cfg = ReproduceConfig(duration=1.5)
    plant, traj, ctrl = build(cfg, name)
    assert ctrl.supports_float_path()
    tensor_act = ctrl.act
    checked = []

    def act(k, state):
        tau = tensor_act(k, state)
        tau_f = torch.tensor(ctrl.act_float(k, state[0].tolist()), dtype=torch.float64)
        e = ctrl.error(k, state)[0]
        ff = tau[0] - e @ ctrl.pd_gain_T  # the feed-forward both paths add (zero for PD)
        terms = torch.cat([ctrl.pd_gain_T * e[:, None], ff[None, :]], 0).t()  # (m, m*n + 1)
        assert bool(((tau_f - tau[0]).abs() <= _sum_bound(terms) + 1e-300).all()), (k, tau_f - tau[0])
        if getattr(ctrl, "_R_rows", None):  # adaptive: the stored e^T P b_i row of this step
            row = torch.tensor(ctrl._R_rows.pop(), dtype=torch.float64)
            ctrl._R_rows = None  # the law integrates the tensor path's rows
            ref = ctrl._R[k - ctrl._k0]
            bound = _sum_bound((ctrl.PB * e[:, None]).t())
            assert bool(((row - ref).abs() <= bound + 1e-300).all()), (k, row - ref)
        checked.append(k)
        return tau

    ctrl.act = act  # an instance attribute: the tensor path calls it
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, float_path=False)
    assert checked == list(range(rec.steps)) and rec.diverged_at is None


# Whole runs: how far the two paths may drift apart. The paths differ per step by the rounding that the
# test above bounds (~1e-15 relative); the loop amplifies it. Measured on the default 1.5 s runs
# (tensor path against itself with q1(0) perturbed by delta = 1e-12 and 1e-10): max state deviation /
# delta = 5.7 (pd), 26 (pd_exact_ff), 2.9 (rbf_grid) and, for the AFNC, 88-3300 with the defaults before
# issue 11, 24-245 with its first pass's defaults and 14-19 with its second pass's (learning, refits and
# the law's boundary cases make it nonlinear in delta). With ~1e-15 injected at each of 1500 steps the
# drift is then at most ~1e-15 * 1500 * 3300 = 5e-9 for the AFNC (measured: 1.1e-9 and 3.1e-9 on two
# machines with the earlier defaults, 2.8e-10 with issue 11's first pass, 0 with its second pass on the
# project machine; below 1e-14 for the fixed controllers). The tolerances are 200x (AFNC) and 1000x
# (fixed) those bounds: loose enough for any machine of this kind, far below any real mismatch (a wrong
# sign or gain in the float PD term moves the state by > 1e-2 within 0.2 s).
_RUN_TOL = {"pd": 1e-11, "pd_exact_ff": 1e-11, "rbf_grid": 1e-11, "afnc": 1e-6}


@pytest.mark.parametrize("name", ["pd", "pd_exact_ff", "rbf_grid", "afnc"])
def test_float_path_equals_tensor_path(name):
    records = []
    for float_path in (False, True):
        cfg = ReproduceConfig(duration=1.5)
        plant, traj, ctrl = build(cfg, name)
        assert ctrl.supports_float_path() and plant.supports_float_path()
        records.append(simulate(plant, ctrl, traj, cfg.duration, cfg.dt, float_path=float_path))
    a, b = records
    tol = _RUN_TOL[name]
    torch.testing.assert_close(b.state, a.state, rtol=0, atol=tol)
    # torque = PD gain (~1e2 N m/rad) times the state difference, plus the network's feed-forward
    torch.testing.assert_close(b.torque, a.torque, rtol=0, atol=tol * 1e3)
    torch.testing.assert_close(b.trial_rmse, a.trial_rmse, rtol=0, atol=tol)
    # discrete decisions far from their thresholds at this drift: the rule counts (the learner's add and
    # prune decisions) match; the law's cases are checked per step by the kernels' own tests
    assert b.rules.tolist() == a.rules.tolist()
    if a.w_norm.numel():
        torch.testing.assert_close(b.w_norm, a.w_norm, rtol=tol, atol=0)


def test_float_path_falls_back_or_refuses_where_it_does_not_apply():
    plant, traj = _arm()

    class Custom(PDController):  # overrides act only: its act_float would be PDController's
        def act(self, k, state):
            return super().act(k, state) * 0.5

    custom = Custom(K)
    assert not custom.supports_float_path()
    half = simulate(plant, custom, traj, 0.5, 1e-3)  # auto: the tensor path, with the override
    full = simulate(plant, PDController(K), traj, 0.5, 1e-3)
    torch.testing.assert_close(half.torque[0], full.torque[0] * 0.5)
    with pytest.raises(ValueError, match="float_path=True"):
        simulate(plant, custom, traj, 0.5, 1e-3, float_path=True)
    with pytest.raises(ValueError, match="float_path=True"):  # two plants
        two = torch.zeros(2, 4, dtype=torch.float64)
        simulate(plant, PDController(K), traj, 0.5, 1e-3, initial_state=two, float_path=True)
    assert not PDController(K, pd="model").supports_float_path()
    assert not PDController(K.float()).supports_float_path()


@pytest.mark.parametrize("float_path", [False, True])
def test_a_blow_up_inside_a_step_is_recorded_not_raised(float_path):
    """A disturbance 1e4 times the paper's drives the arm to inf within an RK4 step (cos(inf) in a stage):
    the run ends as diverged, with the steps before it, instead of raising math's ValueError."""
    plant = TwoLinkArm(disturbance=Disturbance(amplitude=(1e6, 5e5)))
    rec = simulate(plant, PDController(K, pd="torque"), EllipseTrajectory(), 3.0, 1e-3, float_path=float_path)
    assert rec.diverged_at is not None and rec.steps < 3000


def test_divergence_is_recorded_alike_on_both_paths():
    recs = []
    for float_path in (False, True):
        plant, traj = _arm()
        ctrl = PDController(K, pd="torque")
        ctrl.pd_gain_T.mul_(-50.0)
        recs.append(simulate(plant, ctrl, traj, 5.0, 1e-3, float_path=float_path))
    a, b = recs
    assert a.diverged_at is not None and a.diverged_at == b.diverged_at and a.steps == b.steps


def test_default_reproduce_meets_the_papers_claims():
    """The paper's section 5 from rest with the defaults of `afnc reproduce`: per-trial RMSE <= 0.05 rad
    on both joints from trial 3, <= 0.01 rad in trial 10, 6 +- 3 rules at the end, the bound held. (A
    tuned point of a chaotic loop: this guards it against regressions of the learner, law or plant.)"""
    from afnc_torch.sim.experiment import run

    rec, ctrl = run(ReproduceConfig())
    rmse = rec.trial_rmse[:, 0]
    assert rec.diverged_at is None and rmse.shape == (10, 2)
    assert bool((rmse[2:] <= 0.05).all()), rmse
    assert bool((rmse[9] <= 0.01).all()), rmse[9]
    assert 3 <= int(rec.rules[-1]) <= 9
    assert rec.max_norm_ratio() <= 1.0 + 1e-12
