"""Issue 20, item 6: the sensed loop's and the "filtered" reading's per-step work after the speed pass —
the learner's samples against the kernel applied to the recorded residuals, the float path's per-step
function, and the event checks that run only at the events' steps."""

from __future__ import annotations

import torch

from afnc_torch.control.float_plan import smoothing_kernels
from afnc_torch.sensing import sensing_preset
from afnc_torch.sim.experiment import ReproduceConfig, apply_override, build, run_models
from afnc_torch.sim.simulate import simulate


def _cfg(duration: float, sensing: str | None = "realistic", sets=()) -> ReproduceConfig:
    cfg = apply_override(ReproduceConfig(), f"duration={duration}")
    for s in sets:
        cfg = apply_override(cfg, s)
    if sensing is not None:
        cfg.sensing = sensing_preset(sensing)
    return cfg


def test_filtered_samples_are_the_kernel_on_the_recorded_residuals():
    """Each learner sample of the default ("filtered", samples on the desired path) under realistic
    sensing against the definition, from the record alone: at block end k the input is z_bar_d(c),
    c = k - N, and the target tau_nom(z_bar_d(c)) + sum_i w_i r_(k-2N+i), r_i = tau_i - tau_nom(y_i, a_i)
    with y the measured state, tau the applied torque, a_i = (y'_(i+1) - y'_i) / dt, tau_nom the nominal
    model's tensor inverse dynamics (torch's cos: to 1e-9) and w of :func:`smoothing_kernels`; one sample
    at every learner step from the first with 2N residuals on (k = 49, 59, ..., 599), and the law at every
    block end without a sample (k = 9, 19, 29, 39 and the last step, 604, of a partial block)."""
    cfg = _cfg(0.605)
    plant, traj, ctrl = build(cfg)
    got, law = [], []
    own = ctrl.learner.observe
    own_law = ctrl._adapt_block
    ctrl._adapt_block = lambda k: (law.append(k), own_law(k))[1]

    def hook(x, t, own=own):
        got.append((x.clone(), t.clone()))
        return own(x, t)

    ctrl.learner.observe = hook
    meas, act, events = run_models(cfg, plant)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, measurement=meas, actuator=act,
                   plant_events=events)
    N, dt = ctrl.filter_steps, cfg.dt
    _, w = smoothing_kernels(N, dt, ctrl.config.filter_degree)
    y, tau = rec.measured[:, 0], rec.torque[:, 0]  # (T, 4), (T, 2)
    a = (y[1:, 2:] - y[:-1, 2:]) / dt  # a_i, i = 0..T-2
    r = tau[:-1] - ctrl.nominal(y[:-1, :2], y[:-1, 2:], a)  # r_i
    zd = ctrl._zd
    steps = []
    for x, t in got:
        c = int(torch.nonzero((zd == x).all(1))[0, 0])
        k = c + N
        steps.append(k)
        want = torch.tensor(w, dtype=torch.float64) @ r[k - 2 * N:k] + ctrl.nominal(
            x[None, :2], x[None, 2:4], x[None, 4:])[0]
        assert torch.allclose(t, want, rtol=1e-9, atol=1e-9), (k, t, want)
    assert steps == list(range(2 * N + 9, rec.steps, 10)), steps
    # the law at every block end without a sample (a sampled block's step would be overwritten unread by
    # the W(0) the sample re-takes: AFNC._filtered_sample)
    assert law == [k for k in range(9, rec.steps, 10) if k not in steps] + [rec.steps - 1], law
    assert law[:4] == [9, 19, 29, 39] and len(law) == 5


def test_float_update_hands_the_loop_the_filtered_step_and_the_loops_agree():
    """Under no_grad (as simulate runs) the "filtered" reading's float_update is _update_filtered itself;
    with grad on, for the plant's q'', or with an update_float of the instance, the general update_float
    (or the hook); and the float loop is the tensor loop (update with tensors) under realistic sensing."""
    cfg = _cfg(0.5)
    _, _, ctrl = build(cfg)
    with torch.no_grad():
        assert ctrl.float_update() == ctrl._update_filtered
        hooked = lambda *a: None  # noqa: E731
        ctrl.update_float = hooked
        assert ctrl.float_update() is hooked
        del ctrl.update_float
    assert ctrl.float_update() == ctrl.update_float
    _, _, plain = build(_cfg(0.5, sets=["afnc.acceleration=plant"]))
    with torch.no_grad():
        assert plain.float_update() == plain.update_float
    recs = []
    for fp in (None, False):
        plant, traj, ctrl = build(cfg)
        meas, act, events = run_models(cfg, plant)
        recs.append(simulate(plant, ctrl, traj, cfg.duration, cfg.dt, measurement=meas, actuator=act,
                             plant_events=events, float_path=fp))
    a, b = recs
    assert a.info["learner_cases"] == b.info["learner_cases"] and b.info["learner_cases"]["D"] > 10
    # whole runs to test_simulate's tolerance for the AFNC (the two paths' per-step rounding through the
    # loop; measured here: equal bit for bit)
    torch.testing.assert_close(a.state, b.state, rtol=0, atol=1e-6)
    torch.testing.assert_close(a.torque, b.torque, rtol=0, atol=1e-3)


def test_events_fire_at_their_steps_only():
    """Three events (inside step 10, on the grid at step 20, inside step 30) and one before the first
    step, in the sensed loop: each called once, after the torque of its step where it falls inside one,
    before it where on the grid (the controller's last step seen at each call: 10, 19, 30; -1 for the
    one before the run), in time order."""
    cfg = _cfg(0.05)
    plant, traj, ctrl = build(cfg, "pd")
    meas, _, _ = run_models(cfg, plant)
    seen, calls = [-1], []
    own = ctrl.act_float

    def act_float(k, x, own=own):
        seen[0] = k
        return own(k, x)

    ctrl.act_float = act_float
    events = [(t, lambda p, t=t: calls.append((t, seen[0]))) for t in (0.0305, 0.02, -0.001, 0.0105)]
    simulate(plant, ctrl, traj, cfg.duration, cfg.dt, measurement=meas, plant_events=events)
    assert calls == [(-0.001, -1), (0.0105, 10), (0.02, 19), (0.0305, 30)], calls
