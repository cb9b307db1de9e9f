"""simulate's per-trial hook: it sees exactly record.trial_rmse, on the float path and the tensor path;
stopping early (True or StopSimulation) truncates the record; a partial last trial and a diverged trial
are reported after the loop; without a hook the run is unchanged."""

import pytest
import torch

from afnc_torch.control import PDController, pd_gain_matrix
from afnc_torch.plants import TwoLinkArm
from afnc_torch.sim.experiment import ReproduceConfig, apply_override, build
from afnc_torch.sim.simulate import StopSimulation, simulate
from afnc_torch.trajectories import Disturbance, EllipseTrajectory

K = pd_gain_matrix([25.0, 25.0], [7.0, 7.0])


def _afnc(duration=3.0):
    cfg = ReproduceConfig()
    cfg = apply_override(cfg, f"duration={duration}")
    torch.manual_seed(0)
    return build(cfg)


class Recorder:
    def __init__(self, stop_at=None, raise_at=None):
        self.seen, self.stop_at, self.raise_at = [], stop_at, raise_at

    def __call__(self, i, rmse):
        self.seen.append((i, rmse.clone()))
        if i == self.raise_at:
            raise StopSimulation
        return i == self.stop_at


@pytest.mark.parametrize("float_path", [True, False])
def test_hook_sees_exactly_the_records_trial_rmse(float_path):
    plant, traj, ctrl = _afnc(3.0)
    hook = Recorder()
    rec = simulate(plant, ctrl, traj, 3.0, 1e-3, trial_callback=hook, float_path=float_path)
    assert [i for i, _ in hook.seen] == [0, 1, 2]
    for i, r in hook.seen:
        assert r.shape == (1, 2)
        assert torch.equal(r, rec.trial_rmse[i])  # bit for bit, not to a tolerance
    assert rec.stopped_at is None


@pytest.mark.parametrize("float_path", [True, False])
def test_hook_does_not_change_the_run(float_path):
    plant, traj, ctrl = _afnc(2.0)
    a = simulate(plant, ctrl, traj, 2.0, 1e-3, float_path=float_path)
    plant, traj, ctrl = _afnc(2.0)
    b = simulate(plant, ctrl, traj, 2.0, 1e-3, float_path=float_path, trial_callback=lambda i, r: None)
    assert torch.equal(a.state, b.state) and torch.equal(a.trial_rmse, b.trial_rmse)
    assert torch.equal(a.rules, b.rules)


@pytest.mark.parametrize("float_path", [True, False])
@pytest.mark.parametrize("how", ["return", "raise"])
def test_early_stop_truncates_the_record(float_path, how):
    plant, traj, ctrl = _afnc(4.0)
    full = simulate(plant, ctrl, traj, 4.0, 1e-3, float_path=float_path)
    plant, traj, ctrl = _afnc(4.0)
    hook = Recorder(stop_at=1) if how == "return" else Recorder(raise_at=1)
    rec = simulate(plant, ctrl, traj, 4.0, 1e-3, trial_callback=hook, float_path=float_path)
    assert [i for i, _ in hook.seen] == [0, 1]
    assert rec.stopped_at == pytest.approx(2.0)
    assert rec.steps == 2000 and rec.trial_rmse.shape == (2, 1, 2)
    assert rec.block_times.numel() == rec.rules.numel() == 200  # the learner's blocks up to the stop
    # the first two trials are the full run's, exactly (the run is deterministic)
    assert torch.equal(rec.trial_rmse, full.trial_rmse[:2])
    assert torch.equal(rec.state, full.state[:2000])


def test_partial_last_trial_is_reported_after_the_loop():
    plant, traj = TwoLinkArm(disturbance=Disturbance()), EllipseTrajectory()
    hook = Recorder(stop_at=2)  # True at the partial trial (after the loop) changes nothing
    rec = simulate(plant, PDController(K, pd="torque"), traj, 2.6, 1e-3, trial_callback=hook)
    assert rec.trial_rmse.shape[0] == 3  # two full trials and a 0.6 one
    assert [i for i, _ in hook.seen] == [0, 1, 2]
    assert all(torch.equal(r, rec.trial_rmse[i]) for i, r in hook.seen)
    assert rec.stopped_at is None and rec.steps == 2600


def test_last_full_trial_returning_true_is_not_an_early_stop():
    plant, traj = TwoLinkArm(disturbance=Disturbance()), EllipseTrajectory()
    rec = simulate(plant, PDController(K, pd="torque"), traj, 2.0, 1e-3, trial_callback=lambda i, r: True)
    assert rec.stopped_at == pytest.approx(1.0) and rec.steps == 1000
    rec = simulate(plant, PDController(K, pd="torque"), traj, 1.0, 1e-3, trial_callback=lambda i, r: True)
    assert rec.stopped_at is None and rec.steps == 1000


def test_batch_of_plants_hook_rmse_per_plant():
    plant, traj = TwoLinkArm(disturbance=Disturbance()), EllipseTrajectory()
    x0 = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.2, -0.1, 0.0, 0.0]], dtype=torch.float64)
    hook = Recorder()
    rec = simulate(plant, PDController(K, pd="torque"), traj, 2.0, 1e-3, initial_state=x0,
                   trial_callback=hook)
    assert [r.shape for _, r in hook.seen] == [(2, 2), (2, 2)]
    assert all(torch.equal(r, rec.trial_rmse[i]) for i, r in hook.seen)


@pytest.mark.parametrize("float_path", [True, False])
def test_diverged_run_reports_its_trials(float_path):
    # a disturbance 1000x the paper's: the arm under PD runs away at t = 0.239 s (measured), inside the
    # first trial; the record holds that one partial trial and the hook sees it after the loop
    plant, traj = TwoLinkArm(disturbance=Disturbance(scale=1e3)), EllipseTrajectory()
    hook = Recorder()
    rec = simulate(plant, PDController(K, pd="torque"), traj, 5.0, 1e-3, trial_callback=hook,
                   float_path=float_path)
    assert rec.diverged_at is not None and rec.diverged_at < 1.0
    assert rec.trial_rmse.shape[0] == 1
    assert [i for i, _ in hook.seen] == [0]
    assert torch.equal(hook.seen[0][1], rec.trial_rmse[0])
