"""Tests for the companion-form base (eq. 1) and the two-link arm (eq. 25), against independent oracles."""

import math
from pathlib import Path

import pytest
import torch
from torch.testing import assert_close

from afnc_torch.plants import (
    DEFAULT_URDF,
    INTEGRATORS,
    CompanionSystem,
    TwoLinkArm,
    arm_coefficients,
    read_two_link_urdf,
    rk4_step,
    semi_implicit_euler_step,
)
from afnc_torch.trajectories import Disturbance

from .conftest import tol

# the paper's parameters (sec. 5), written out independently of the URDF
PAPER = dict(m1=1.0, l1=1.0, me=2.0, delta_e=math.radians(30.0), I1=0.12, lc1=0.5, Ie=0.25, lce=0.6)


def paper_coefficients():
    p = PAPER
    a1 = p["I1"] + p["m1"] * p["lc1"] ** 2 + p["Ie"] + p["me"] * p["lce"] ** 2 + p["me"] * p["l1"] ** 2
    a2 = p["Ie"] + p["me"] * p["lce"] ** 2
    a3 = p["me"] * p["l1"] * p["lce"] * math.cos(p["delta_e"])
    a4 = p["me"] * p["l1"] * p["lce"] * math.sin(p["delta_e"])
    return a1, a2, a3, a4


def random_state(batch, dtype, seed=0, speed=3.0):
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(batch, 2, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    qd = (torch.rand(batch, 2, generator=g, dtype=torch.float64) * 2 - 1) * speed
    return q.to(dtype), qd.to(dtype)


def per_arm(batch, seed=1):
    g = torch.Generator().manual_seed(seed)
    return dict(
        me=1.0 + 3.0 * torch.rand(batch, generator=g, dtype=torch.float64),
        delta_e=torch.rand(batch, generator=g, dtype=torch.float64) * math.radians(60),
        Ie=0.1 + 0.3 * torch.rand(batch, generator=g, dtype=torch.float64),
    )


@pytest.fixture(scope="module")
def arm():
    return TwoLinkArm()


# ---- URDF and constants ----
def test_urdf_gives_the_papers_parameters_and_constants(arm):
    p = read_two_link_urdf()
    for name, value in PAPER.items():
        assert getattr(p, name) == pytest.approx(value, rel=1e-14, abs=1e-14), name
    assert_close(
        arm.coefficients, torch.tensor(paper_coefficients(), dtype=torch.float64), rtol=1e-14, atol=1e-14
    )
    assert arm.batch_size is None and Path(arm.urdf) == DEFAULT_URDF


def test_arm_coefficients_accepts_tensors():
    a = arm_coefficients(
        *(torch.tensor(PAPER[k]) for k in ("m1", "l1", "lc1", "I1", "me", "lce", "delta_e", "Ie"))
    )
    assert_close(torch.stack(a).double(), torch.tensor(paper_coefficients(), dtype=torch.float64))


def test_mass_matrix_formula_and_spd(arm, dtype):
    q, _ = random_state(64, dtype)
    a1, a2, a3, a4 = paper_coefficients()
    m = arm.mass_matrix(q)
    c, s = torch.cos(q[:, 1]), torch.sin(q[:, 1])
    assert_close(m[:, 0, 0], a1 + 2 * a3 * c + 2 * a4 * s, rtol=tol(dtype)[0], atol=10 * tol(dtype)[1])
    assert_close(m[:, 0, 1], a2 + a3 * c + a4 * s, rtol=tol(dtype)[0], atol=10 * tol(dtype)[1])
    assert_close(m, m.transpose(-1, -2), rtol=0, atol=0)
    assert bool((torch.linalg.eigvalsh(m.double()) > 0).all())
    assert m.dtype == dtype


def test_mass_matrix_spd_with_per_arm_parameters():
    params = per_arm(128)
    params["me"] = params["me"] + 0.0
    arm = TwoLinkArm(**params)
    q, _ = random_state(128, torch.float64)
    m = arm.mass_matrix(q)
    assert_close(m, m.transpose(-1, -2), rtol=0, atol=0)
    assert bool((torch.linalg.eigvalsh(m) > 0).all())


def test_bias_equals_coriolis_matrix_times_qd_and_skew_symmetry(arm):
    q, qd = random_state(32, torch.float64)
    q.requires_grad_(True)
    # M'(q, qd) = dM/dq qd, through autograd (forward-mode)
    _, m_dot = torch.func.jvp(arm.mass_matrix, (q,), (qd,))
    c = arm.coriolis_matrix(q, qd)
    n = m_dot - 2 * c
    assert_close(n + n.transpose(-1, -2), torch.zeros_like(n), rtol=0, atol=1e-12)
    assert_close((c @ qd.unsqueeze(-1)).squeeze(-1), arm.bias(q, qd))


def _rot_z(angle):
    c, s = torch.cos(angle), torch.sin(angle)
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack(
        [torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2
    )


def _lagrangian_m_and_q(q, qd, urdf=DEFAULT_URDF):
    """M and Q from the Lagrangian T = sum 1/2 m |v_c|^2 + 1/2 Izz w^2 of the URDF's links, by autograd
    (no closed form). Masses, inertias, centres of mass and joint origins are read with pytorch-kinematics'
    URDF parser; the link frames are composed here and checked against the pytorch-kinematics chain (whose
    forward kinematics is not twice differentiable, so it cannot give the Coriolis terms itself)."""
    import pytorch_kinematics as pk
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    text = Path(urdf).read_text()
    robot = URDF.from_xml_string(text)
    joints = {j.name: j for j in robot.joints}
    o2 = torch.tensor(joints["joint2"].origin.xyz, dtype=torch.float64)
    q = q.clone().requires_grad_(True)
    qd = qd.clone().requires_grad_(True)
    r1 = _rot_z(q[:, 0])
    r2 = r1 @ _rot_z(q[:, 1])
    frames = {"link1": (r1, torch.zeros(q.shape[0], 3, dtype=torch.float64)), "link2": (r2, r1 @ o2)}
    chain = pk.build_serial_chain_from_urdf(text, "end_effector").to(dtype=torch.float64)
    fk = chain.forward_kinematics(q.detach(), end_only=False)
    for name, (rot, pos) in frames.items():
        mat = fk[name].get_matrix()
        assert_close(rot.detach(), mat[:, :3, :3], rtol=1e-6, atol=1e-6)
        assert_close(pos.detach(), mat[:, :3, 3], rtol=1e-6, atol=1e-6)
    energy = torch.zeros(q.shape[0], dtype=torch.float64)
    for name, (rot, pos) in frames.items():
        inertial = robot.link_map[name].inertial
        com = torch.tensor(inertial.origin.xyz, dtype=torch.float64)
        p = rot @ com + pos  # world position of the centre of mass
        v = torch.stack(
            [(torch.autograd.grad(p[:, k].sum(), q, create_graph=True)[0] * qd).sum(-1) for k in range(3)], -1
        )
        theta = torch.atan2(rot[:, 1, 0], rot[:, 0, 0])
        omega = (torch.autograd.grad(theta.sum(), q, create_graph=True)[0] * qd).sum(-1)
        energy = energy + 0.5 * inertial.mass * (v * v).sum(-1) + 0.5 * inertial.inertia.izz * omega**2
    dt_dqd = torch.autograd.grad(energy.sum(), qd, create_graph=True)[0]
    dt_dq = torch.autograd.grad(energy.sum(), q, create_graph=True)[0]
    mass = torch.stack(
        [torch.autograd.grad(dt_dqd[:, i].sum(), qd, retain_graph=True)[0] for i in range(2)], 1
    )
    # d/dt (dT/dqd) = (d^2T / dqd dq) qd + M qdd ; Q = (d^2T / dqd dq) qd - dT/dq
    mixed = torch.stack(
        [(torch.autograd.grad(dt_dqd[:, i].sum(), q, retain_graph=True)[0] * qd).sum(-1) for i in range(2)],
        -1,
    )
    return mass.detach(), (mixed - dt_dq).detach(), energy.detach()


def test_mass_matrix_and_bias_equal_the_lagrangian_of_the_urdf(arm):
    q, qd = random_state(16, torch.float64)
    mass, bias, energy = _lagrangian_m_and_q(q, qd)
    assert_close(arm.mass_matrix(q), mass, rtol=1e-12, atol=1e-12)
    assert_close(arm.bias(q, qd), bias, rtol=1e-12, atol=1e-12)
    assert_close(arm.kinetic_energy(q, qd), energy, rtol=1e-12, atol=1e-12)


def test_kinematics_from_the_urdf_chain(arm, dtype):
    q, _ = random_state(8, dtype)
    l1, l2 = 1.0, 1.0
    q1, q12 = q[:, 0], q[:, 0] + q[:, 1]
    expect = torch.stack(
        [l1 * torch.cos(q1) + l2 * torch.cos(q12), l1 * torch.sin(q1) + l2 * torch.sin(q12)], -1
    )
    assert_close(arm.end_effector(q), expect, rtol=1e-5, atol=1e-5)
    jac = torch.stack(
        [
            torch.stack([-l1 * torch.sin(q1) - l2 * torch.sin(q12), -l2 * torch.sin(q12)], -1),
            torch.stack([l1 * torch.cos(q1) + l2 * torch.cos(q12), l2 * torch.cos(q12)], -1),
        ],
        -2,
    )
    assert_close(arm.jacobian(q), jac, rtol=1e-5, atol=1e-5)
    assert arm.end_effector(q).dtype == dtype


# ---- dynamics ----
def test_inverse_dynamics_inverts_acceleration(dtype):
    arm = TwoLinkArm(**per_arm(20))
    q, qd = random_state(20, dtype)
    g = torch.Generator().manual_seed(3)
    tau = (50 * torch.randn(20, 2, generator=g, dtype=torch.float64)).to(dtype)
    tau_d = (20 * torch.randn(20, 2, generator=g, dtype=torch.float64)).to(dtype)
    qdd = arm.acceleration(q, qd, tau, tau_d)
    rtol, atol = (1e-4, 1e-3) if dtype == torch.float32 else (1e-10, 1e-10)
    assert_close(arm.inverse_dynamics(q, qd, qdd, tau_d), tau, rtol=rtol, atol=atol)
    # and the closed form equals a general linear solve of M qdd = tau - Q - tau_d
    m = arm.mass_matrix(q.double())
    rhs = tau.double() - arm.bias(q.double(), qd.double()) - tau_d.double()
    assert_close(qdd.double(), torch.linalg.solve(m, rhs), rtol=10 * tol(dtype)[0], atol=100 * tol(dtype)[1])


def test_companion_form_maps(arm, dtype):
    q, qd = random_state(10, dtype)
    state = torch.cat([q, qd], -1)
    tau = torch.randn(10, 2, dtype=dtype)
    tau_d = torch.randn(10, 2, dtype=dtype)
    g = arm.G(state)
    assert_close(g, torch.linalg.inv(arm.mass_matrix(q)), rtol=tol(dtype)[0] * 10, atol=tol(dtype)[1] * 10)
    composed = arm.F(state) + (g @ tau.unsqueeze(-1)).squeeze(-1) + arm.D(state, tau_d)
    assert_close(
        composed, arm.acceleration(q, qd, tau, tau_d), rtol=tol(dtype)[0] * 10, atol=tol(dtype)[1] * 10
    )
    generic = CompanionSystem.highest_derivative(arm, state, tau, tau_d)  # the base class's F + G u + D
    assert_close(
        arm.highest_derivative(state, tau, tau_d), generic, rtol=tol(dtype)[0] * 10, atol=tol(dtype)[1] * 10
    )
    assert_close(arm.derivative(state, tau, 0.0, tau_d)[:, :2], qd)
    assert arm.state_dim == 4 and arm.order == 2 and arm.m == 2


def _energy_error(arm, state, dt, horizon=1.0):
    """max over the run and the batch of |T(t) - T(0)| with zero torque and no disturbance."""
    e0 = arm.kinetic_energy(state[:, :2], state[:, 2:])
    zero = torch.zeros(state.shape[0], 2, dtype=state.dtype)
    x, worst = state, 0.0
    for k in range(round(horizon / dt)):
        x = arm.step(x, zero, k * dt, dt)
        worst = max(worst, (arm.kinetic_energy(x[:, :2], x[:, 2:]) - e0).abs().max().item())
    return worst, e0


def test_rk4_conserves_kinetic_energy_to_fourth_order(arm):
    # The sup over the run is the measure: at a fixed end time the dt^4 term of this integrable system's
    # energy error oscillates and can vanish, and end-point errors then fall like dt^5.
    q, qd = random_state(3, torch.float64, seed=5, speed=4.0)
    state = torch.cat([q, qd], -1)
    dts = [0.01, 0.005, 0.0025]
    errors = [_energy_error(arm, state, dt)[0] for dt in dts]
    design = torch.stack([torch.log(torch.tensor(dts)), torch.ones(len(dts))], -1).double()
    slope = torch.linalg.lstsq(design, torch.log(torch.tensor(errors, dtype=torch.float64)).unsqueeze(-1))
    slope = slope.solution[0, 0].item()
    assert 3.5 <= slope <= 4.5, (slope, errors)
    assert errors[-1] < 1e-6


def _single_arm_stepper(arm, path):
    """One arm's step as a function of Python-float lists, through the path under test."""
    if path == "float_functions":
        return arm.float_functions()[0]

    def step(x, u, t, dt):  # step() at B = 1: the scalar RK4 kernel
        out = arm.step(torch.tensor([x], dtype=torch.float64), torch.tensor([u], dtype=torch.float64), t, dt)
        return out[0].tolist()

    return step


@pytest.mark.parametrize("path", ["float_functions", "step_B1"])
def test_single_arm_rk4_is_fourth_order(path):
    """The single-arm RK4 kernel (simulate's float path and step() at B = 1) against properties no other
    kernel supplies: with zero torque the kinetic energy is conserved, and its worst drift over the run
    falls like dt^4; under torque and the paper's disturbance (stage times matter), the end-state error
    of step halving falls like dt^4 (Richardson: |x_dt - x_dt/2| ~ dt^4). Wrong RK4 weights or stage times
    give slopes near 2."""
    arm0 = TwoLinkArm()
    x0 = [0.4, -1.1, 3.0, -2.5]
    step = _single_arm_stepper(arm0, path)

    def energy(x):
        q = torch.tensor([x[:2]], dtype=torch.float64)
        qd = torch.tensor([x[2:]], dtype=torch.float64)
        return float(arm0.kinetic_energy(q, qd)[0])

    def drift(dt, horizon=1.0):
        x, e0, worst = x0, energy(x0), 0.0
        for k in range(round(horizon / dt)):
            x = step(x, [0.0, 0.0], k * dt, dt)
            worst = max(worst, abs(energy(x) - e0))
        return worst

    dts = [0.02, 0.01, 0.005]
    errs = [drift(dt) for dt in dts]
    slopes = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(3.5 <= sl <= 4.6 for sl in slopes), (slopes, errs)

    arm = TwoLinkArm(disturbance=Disturbance())
    step = _single_arm_stepper(arm, path)

    # the torque is a zero-order hold of period 0.008 s, so that every grid (each dt divides the period)
    # holds the same piecewise-constant torque and the comparison is of the integrator alone
    def end_state(dt, hold=0.008, horizon=0.4):
        x = x0
        per = round(hold / dt)
        for k in range(round(horizon / dt)):
            t0 = (k // per) * hold
            x = step(x, [40.0 * math.cos(3.0 * t0), -25.0], k * dt, dt)
        return torch.tensor(x, dtype=torch.float64)

    xs = [end_state(dt) for dt in (0.002, 0.001, 0.0005, 0.00025)]
    diffs = [float((xs[i] - xs[i + 1]).abs().max()) for i in range(3)]
    slopes = [math.log2(diffs[i] / diffs[i + 1]) for i in range(2)]
    assert all(3.5 <= sl <= 4.6 for sl in slopes), (slopes, diffs)


def test_energy_conserved_in_float32(arm):
    q, qd = random_state(4, torch.float32, seed=6, speed=2.0)
    err, e0 = _energy_error(arm, torch.cat([q, qd], -1), 0.01, horizon=0.5)
    assert err < 1e-4 * float(e0.max())


def test_semi_implicit_euler_is_first_order(arm):
    q, qd = random_state(2, torch.float64, seed=7, speed=2.0)
    state0 = torch.cat([q, qd], -1)
    zero = torch.zeros(2, 2, dtype=torch.float64)

    def run(dt, method):
        x = state0
        for k in range(round(0.5 / dt)):
            x = arm.step(x, zero, k * dt, dt, method=method)
        return x

    ref = run(0.001, "rk4")
    errs = [(run(dt, "semi_implicit_euler") - ref).abs().max().item() for dt in (0.01, 0.005, 0.0025)]
    orders = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
    assert all(0.8 <= o <= 1.3 for o in orders), (orders, errs)


# ---- fused kernels equal the generic RK4; batch equals loop ----
@pytest.mark.parametrize("batch", [1, 6])
@pytest.mark.parametrize("case", ["plain", "tau_d", "model", "per_arm_time", "per_arm_params"])
def test_fused_step_equals_generic_rk4(dtype, batch, case):
    params = per_arm(batch) if case == "per_arm_params" else {}
    disturbance = Disturbance() if case in ("model", "per_arm_time") else None
    arm = TwoLinkArm(disturbance=disturbance, **params)
    q, qd = random_state(batch, dtype, seed=11)
    state = torch.cat([q, qd], -1)
    tau = (20 * torch.randn(batch, 2, generator=torch.Generator().manual_seed(2), dtype=torch.float64)).to(
        dtype
    )
    tau_d = torch.full((batch, 2), 7.0, dtype=dtype) if case == "tau_d" else None
    t, dt = 0.37, 0.01
    if case == "per_arm_time":
        t = torch.linspace(0.0, 1.0, batch, dtype=dtype)
        dt = torch.linspace(0.002, 0.02, batch, dtype=dtype)
    fused = arm.step(state, tau, t, dt, tau_d)
    tt = t.unsqueeze(-1) if isinstance(t, torch.Tensor) else t
    dd = dt.unsqueeze(-1) if isinstance(dt, torch.Tensor) else dt
    generic = rk4_step(arm, state, tau, tt, dd, tau_d)
    rtol, atol = tol(dtype)
    assert_close(fused, generic, rtol=10 * rtol, atol=10 * atol)
    assert fused.dtype == dtype and fused.shape == (batch, 4)


class _PlainModel:
    """A state-independent disturbance model without ``evaluate_float`` (the tensor fallback)."""

    depends_on_state = False

    def __call__(self, t, state):
        return Disturbance(amplitude=(30.0, -20.0), frequency=2.0)(t, state)


@pytest.mark.parametrize("batch", [1, 2500])
def test_fused_step_in_chunks_and_generic_models(monkeypatch, dtype, batch):
    import afnc_torch.plants.two_link_kernels as kernels

    monkeypatch.setattr(kernels, "CHUNK_BYTES", 4096)  # chunks of 1024 arms: 3 chunks for B = 2500
    params = per_arm(batch, seed=21)
    arm = TwoLinkArm(disturbance=_PlainModel(), **params)
    q, qd = random_state(batch, dtype, seed=22)
    state = torch.cat([q, qd], -1)
    tau = torch.randn(batch, 2, dtype=dtype)
    dt = torch.linspace(0.001, 0.01, batch, dtype=dtype)
    fused = arm.step(state, tau, 0.2, dt)
    generic = rk4_step(arm, state, tau, 0.2, dt.unsqueeze(-1))
    rtol, atol = tol(dtype)
    assert_close(fused, generic, rtol=10 * rtol, atol=10 * atol)
    # a column-major state (what the fused kernel returns) enters the next step without copies: same result
    again = arm.step(fused, tau, 0.2, dt)
    assert_close(again, arm.step(fused.contiguous(), tau, 0.2, dt), rtol=0, atol=0)


def test_batch_equals_loop(dtype):
    batch = 5
    params = per_arm(batch)
    arm = TwoLinkArm(disturbance=Disturbance(), **params)
    q, qd = random_state(batch, dtype, seed=12)
    state = torch.cat([q, qd], -1)
    tau = torch.randn(batch, 2, dtype=dtype)
    t = torch.linspace(0.0, 0.5, batch, dtype=dtype)
    batched = arm.step(state, tau, t, 0.005)
    acc = arm.acceleration(q, qd, tau)
    for i in range(batch):
        single = TwoLinkArm(disturbance=Disturbance(), **{k: v[i] for k, v in params.items()})
        rtol, atol = tol(dtype)
        assert_close(
            single.step(state[i : i + 1], tau[i : i + 1], t[i], 0.005),
            batched[i : i + 1],
            rtol=10 * rtol,
            atol=10 * atol,
        )
        assert_close(
            single.acceleration(q[i : i + 1], qd[i : i + 1], tau[i : i + 1]),
            acc[i : i + 1],
            rtol=10 * rtol,
            atol=10 * atol,
        )


def test_step_is_differentiable_when_inputs_require_grad(arm):
    q, qd = random_state(3, torch.float64, seed=13)
    state = torch.cat([q, qd], -1).requires_grad_(True)
    tau = torch.randn(3, 2, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x, u: arm.step(x, u, 0.0, 0.01), (state, tau))
    with torch.no_grad():  # the fused path gives the same values
        assert_close(arm.step(state, tau, 0.0, 0.01), rk4_step(arm, state, tau, 0.0, 0.01))


def test_state_dict_round_trip_and_to():
    arm = TwoLinkArm(**per_arm(4))
    sd = arm.state_dict()
    assert "coefficients" not in sd and sd["me"].shape == (4,)
    other = TwoLinkArm()
    other.load_state_dict(sd)
    assert other.batch_size == 4
    assert_close(other.coefficients, arm.coefficients)
    q, qd = random_state(4, torch.float64)
    x, u = torch.cat([q, qd], -1), torch.randn(4, 2, dtype=torch.float64)
    assert torch.equal(other.step(x, u, 0.1, 0.01), arm.step(x, u, 0.1, 0.01))
    f32 = TwoLinkArm().to(torch.float32)
    assert f32.coefficients.dtype == torch.float32 and f32.me.dtype == torch.float32
    assert f32.step(x.float(), u.float(), 0.0, 0.01).dtype == torch.float32


def test_set_parameters_changes_the_dynamics():
    arm = TwoLinkArm()
    arm.set_parameters(me=torch.tensor([1.0, 4.0]), delta_e=0.0)
    a1, a2, a3, a4 = arm.coefficients
    assert_close(a3, torch.tensor([0.6, 2.4], dtype=torch.float64))
    assert_close(a4, torch.zeros(2, dtype=torch.float64))
    assert arm.batch_size == 2 and "batch_size=2" in repr(arm)
    assert set(arm.physical_parameters()) == {"m1", "l1", "lc1", "I1", "me", "lce", "delta_e", "Ie"}


# ---- the base class on systems with exact solutions ----
class Oscillator(CompanionSystem):
    """z'' = -w^2 z + u, m = 2 independent outputs (exact: cos / sin)."""

    order, m = 2, 2

    def __init__(self, omega=2.0, **kw):
        super().__init__(**kw)
        self.omega = omega

    def F(self, state):  # noqa: N802
        return -(self.omega**2) * state[:, :2]

    def G(self, state):  # noqa: N802
        return torch.eye(2, dtype=state.dtype).expand(state.shape[0], 2, 2)


class Decay(CompanionSystem):
    """z' = -z + D (n = 1, m = 1); with D(t) = cos t the exact solution is known."""

    order, m = 1, 1

    def F(self, state):  # noqa: N802
        return -state

    def G(self, state):  # noqa: N802
        return torch.ones(state.shape[0], 1, 1, dtype=state.dtype)


def test_generic_rk4_on_an_oscillator_is_fourth_order(dtype):
    sys = Oscillator()
    x0 = torch.tensor([[1.0, 0.0, 0.0, 2.0]], dtype=dtype)  # z1 = cos 2t, z2 = sin 2t
    zero = torch.zeros(1, 2, dtype=dtype)
    exact = torch.tensor([[math.cos(2), math.sin(2), -2 * math.sin(2), 2 * math.cos(2)]], dtype=torch.float64)
    errs = []
    for dt in (0.1, 0.05):
        x = x0
        for k in range(round(1.0 / dt)):
            x = sys.step(x, zero, k * dt, dt)
        errs.append((x.double() - exact).abs().max().item())
    if dtype == torch.float64:
        assert 3.5 <= math.log2(errs[0] / errs[1]) <= 4.5
    assert errs[1] < 1e-5


def test_disturbance_model_enters_at_stage_times():
    sys = Decay(disturbance=lambda t, state: torch.cos(torch.as_tensor(t, dtype=state.dtype)).reshape(-1, 1))
    x = torch.zeros(1, 1, dtype=torch.float64)
    dt = 0.01
    for k in range(100):
        x = sys.step(x, torch.zeros(1, 1, dtype=torch.float64), k * dt, dt)
    exact = 0.5 * (math.cos(1) + math.sin(1) - math.exp(-1))  # z' = -z + cos t, z(0) = 0
    assert abs(x.item() - exact) < 1e-9

    # semi-implicit Euler on a third-order system keeps the layout [z, z', z'']
    class Third(CompanionSystem):
        order, m = 3, 1

        def F(self, state):  # noqa: N802
            return torch.zeros(state.shape[0], 1, dtype=state.dtype)

        def G(self, state):  # noqa: N802
            return torch.ones(state.shape[0], 1, 1, dtype=state.dtype)

    y = Third(integrator="semi_implicit_euler").step(torch.zeros(2, 3), torch.ones(2, 1), 0.0, 0.5)
    assert_close(y, torch.tensor([[0.125, 0.25, 0.5]] * 2))
    assert set(INTEGRATORS) == {"rk4", "semi_implicit_euler"}
    assert INTEGRATORS["rk4"] is rk4_step and INTEGRATORS["semi_implicit_euler"] is semi_implicit_euler_step


def test_base_class_maps_are_abstract():
    base = CompanionSystem()
    x = torch.zeros(1, 1)
    with pytest.raises(NotImplementedError):
        base.F(x)
    with pytest.raises(NotImplementedError):
        base.G(x)


# ---- bad input ----
def _state(batch=2, dtype=torch.float64):
    return torch.zeros(batch, 4, dtype=dtype), torch.zeros(batch, 2, dtype=dtype)


@pytest.mark.parametrize(
    "make, exc, match",
    [
        (lambda: (torch.zeros(2, 3, dtype=torch.float64), _state()[1]), ValueError, "state must have shape"),
        (lambda: (torch.zeros(4, dtype=torch.float64), _state()[1]), ValueError, "state must have shape"),
        (lambda: ([[0.0] * 4], _state()[1]), TypeError, "state must be a tensor"),
        (lambda: (torch.zeros(2, 4, dtype=torch.int64), _state()[1]), TypeError, "floating-point"),
        (
            lambda: (torch.tensor([[0.0, float("nan"), 0, 0]] * 2, dtype=torch.float64), _state()[1]),
            ValueError,
            "NaN",
        ),
        (lambda: (_state()[0], torch.zeros(2, 3, dtype=torch.float64)), ValueError, "u must have shape"),
        (lambda: (_state()[0], torch.zeros(3, 2, dtype=torch.float64)), ValueError, "u must have shape"),
        (lambda: (_state()[0], torch.zeros(2, 2, dtype=torch.float32)), TypeError, "dtype"),
        (lambda: (_state()[0], [[0.0, 0.0]] * 2), TypeError, "u must be a tensor"),
        (
            lambda: (_state()[0], torch.tensor([[float("inf"), 0.0]] * 2, dtype=torch.float64)),
            ValueError,
            "u contains",
        ),
    ],
)
def test_step_rejects_bad_state_and_torque(arm, make, exc, match):
    x, u = make()
    with pytest.raises(exc, match=match):
        arm.step(x, u, 0.0, 0.01)


def test_single_arm_path_rejects_non_finite_input(arm):
    x, u = _state(1)
    nan = float("nan")
    with pytest.raises(ValueError, match="state contains NaN"):
        arm.step(torch.tensor([[0.0, 0.0, nan, 0.0]], dtype=torch.float64), u, 0.0, 0.01)
    with pytest.raises(ValueError, match="u contains NaN"):
        arm.step(x, torch.tensor([[0.0, float("inf")]], dtype=torch.float64), 0.0, 0.01)
    with pytest.raises(ValueError, match="tau_d contains NaN"):
        arm.step(x, u, 0.0, 0.01, torch.tensor([[nan, 0.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match="u is on meta"):
        arm.step(x, torch.zeros(1, 2, dtype=torch.float64, device="meta"), 0.0, 0.01)


def test_step_rejects_bad_times_methods_and_disturbances(arm):
    x, u = _state()
    for t, dt, match in [
        (0.0, 0.0, "dt must be positive"),
        (0.0, -1.0, "dt must be positive"),
        (0.0, float("nan"), "dt must be finite"),
        (float("inf"), 0.01, "t must be finite"),
        (torch.zeros(3), 0.01, r"t must have shape"),
        (0.0, torch.tensor([0.01, -0.01]), "dt must be positive"),
        (torch.tensor([0.0, float("nan")]), 0.01, "t must be finite"),
    ]:
        with pytest.raises(ValueError, match=match):
            arm.step(x, u, t, dt)
    with pytest.raises(TypeError, match="dt must be a float"):
        arm.step(x, u, 0.0, "0.01")
    with pytest.raises(ValueError, match="tau_d must have shape"):
        arm.step(x, u, 0.0, 0.01, torch.zeros(3, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="tau_d contains"):
        arm.step(x, u, 0.0, 0.01, torch.full((2, 2), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="unknown integrator"):
        arm.step(x, u, 0.0, 0.01, method="euler")
    with pytest.raises(ValueError, match="unknown integrator"):
        TwoLinkArm(integrator="rk45")
    with pytest.raises(TypeError, match="disturbance must be callable"):
        TwoLinkArm(disturbance=3.0)
    bad_model = Oscillator(disturbance=lambda t, s: [0.0, 0.0])
    with pytest.raises(TypeError, match="disturbance model returned"):
        bad_model.step(x, u, 0.0, 0.01)
    # integer t and dt tensors are accepted and converted
    assert arm.step(x, u, torch.tensor(0), torch.tensor(1)).shape == (2, 4)
    # u of shape (2,) is shared by all arms
    assert_close(arm.step(x, torch.zeros(2, dtype=torch.float64), 0.0, 0.01), arm.step(x, u, 0.0, 0.01))


def test_dynamics_methods_reject_bad_input(arm):
    q = torch.zeros(2, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="q must have shape"):
        arm.mass_matrix(torch.zeros(2, 3, dtype=torch.float64))
    with pytest.raises(TypeError, match="q must be a tensor"):
        arm.mass_matrix([[0.0, 0.0]])
    with pytest.raises(TypeError, match="floating-point"):
        arm.mass_matrix(torch.zeros(2, 2, dtype=torch.int64))
    with pytest.raises(ValueError, match="qd has batch"):
        arm.bias(q, torch.zeros(3, 2, dtype=torch.float64))
    with pytest.raises(TypeError, match="tau has dtype"):
        arm.acceleration(q, q, q.float())
    with pytest.raises(ValueError, match="tau contains NaN"):
        arm.acceleration(q, q, torch.full((2, 2), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="tau_d must have shape"):
        arm.acceleration(q, q, q, torch.zeros(2, dtype=torch.float64))
    with pytest.raises(ValueError, match="qdd must have shape"):
        arm.inverse_dynamics(q, q, torch.zeros(2, 1, dtype=torch.float64))
    with pytest.raises(ValueError, match="state must have shape"):
        arm.F(torch.zeros(2, 3, dtype=torch.float64))
    if torch.device("meta") is not None:
        with pytest.raises(ValueError, match="is on"):
            arm.bias(q, torch.zeros(2, 2, dtype=torch.float64, device="meta"))


def test_bad_parameters_are_rejected_and_leave_the_arm_unchanged():
    for kw, exc, match in [
        (dict(me=0.0), ValueError, "me must be positive"),
        (dict(I1=-0.1), ValueError, "I1 must be positive"),
        (dict(Ie=torch.tensor([0.2, 0.0])), ValueError, "Ie must be positive"),
        (dict(m1=float("nan")), ValueError, "m1 must be finite"),
        (dict(lce=torch.zeros(2, 2) + 1), ValueError, r"shape \(\) or \(B,\)"),
        (dict(me=torch.ones(3), Ie=torch.ones(4)), ValueError, "share one batch size"),
        (dict(me="2"), TypeError, "me must be a float"),
        (dict(me=True), TypeError, "me must be a float"),
    ]:
        with pytest.raises(exc, match=match):
            TwoLinkArm(**kw)
    arm = TwoLinkArm(me=torch.ones(3) * 2)
    before = {k: v.clone() for k, v in arm.physical_parameters().items()}
    coeffs = arm.coefficients.clone()
    with pytest.raises(ValueError, match="unknown or fixed"):
        arm.set_parameters(l1=2.0)
    with pytest.raises(ValueError, match="share one batch size"):
        arm.set_parameters(delta_e=torch.zeros(5))
    with pytest.raises(ValueError, match="Ie must be positive"):
        arm.set_parameters(me=1.0, Ie=-1.0)
    assert all(torch.equal(before[k], v) for k, v in arm.physical_parameters().items())
    assert torch.equal(arm.coefficients, coeffs)
    x, u = _state(2)
    with pytest.raises(ValueError, match="per-arm parameters for B = 3"):
        arm.step(x, u, 0.0, 0.01)
    with pytest.raises(ValueError, match="per-arm parameters for B = 3"):
        arm.mass_matrix(x[:, :2])
    bad = {**arm.state_dict(), "me": torch.tensor([1.0, -1.0, 2.0], dtype=torch.float64)}
    fresh = TwoLinkArm()
    with pytest.raises(RuntimeError, match="me must be positive"):
        fresh.load_state_dict(bad)
    assert fresh.me.shape == () and fresh.batch_size is None  # the failed load changed nothing
    with pytest.raises(RuntimeError, match="l1 must be positive"):
        fresh.load_state_dict({**fresh.state_dict(), "l1": torch.tensor(0.0, dtype=torch.float64)})


URDF_OK = DEFAULT_URDF.read_text()


@pytest.mark.parametrize(
    "edit, match",
    [
        (
            lambda s: (
                s.replace('<link name="link2">', '<link name="other">')
                .replace('child link="link2"', 'child link="other"')
                .replace('parent link="link2"', 'parent link="other"')
            ),
            "missing",
        ),
        (
            lambda s: s.replace('<link name="end_effector"/>', "").replace(
                '<child link="end_effector"/>', '<child link="link2b"/>'
            ),
            "missing",
        ),
        (lambda s: s.replace('<mass value="2.0"/>', '<mass value="0.0"/>'), "mass must be positive"),
        (lambda s: s.replace('izz="0.25"', 'izz="-0.25"'), "positive definite"),
        (
            lambda s: s.replace(
                '<axis xyz="0 0 1"/>\n  </joint>\n\n  <joint name="joint2"',
                '<axis xyz="0 1 0"/>\n  </joint>\n\n  <joint name="joint2"',
            ),
            "turn about",
        ),
        (
            lambda s: s.replace(
                '<origin xyz="1.0 0 0" rpy="0 0 0"/>\n    <axis',
                '<origin xyz="1.0 0.2 0" rpy="0 0 0"/>\n    <axis',
            ),
            "parent's \\+x axis",
        ),
        (
            lambda s: s.replace(
                '<origin xyz="1.0 0 0" rpy="0 0 0"/>\n    <axis',
                '<origin xyz="1.0 0 0" rpy="0 0 0.3"/>\n    <axis',
            ),
            "must not rotate",
        ),
        (
            lambda s: s.replace(
                'type="continuous">\n    <parent link="link1"/>',
                'type="prismatic">\n    <parent link="link1"/>',
            ),
            "expected one of",
        ),
        (
            lambda s: s.replace(
                '<parent link="link1"/>\n    <child link="link2"/>',
                '<parent link="base_link"/>\n    <child link="link2"/>',
            ),
            "no joint from 'link1'",
        ),
        (lambda s: s.replace('xyz="0.519615242270663 -0.3 0"', 'xyz="0 0 0"'), "off the joint axes"),
        (
            lambda s: s.split('<link name="link1">')[0] + '<link name="link1"/>' + s.split("</link>", 1)[1],
            "no <inertial>",
        ),
        (lambda s: s[: len(s) // 2], "not a readable URDF"),
    ],
)
def test_bad_urdf_is_rejected(tmp_path, edit, match):
    path = tmp_path / "arm.urdf"
    text = edit(URDF_OK)
    assert text != URDF_OK
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        TwoLinkArm(path)


def test_missing_urdf_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="URDF file not found"):
        read_two_link_urdf(tmp_path / "none.urdf")


# ---- the single-arm float path (simulate's per-step kernel) ----
@pytest.mark.parametrize("disturbance", [None, "paper"])
def test_float_functions_equal_step_and_acceleration(disturbance):
    model = Disturbance() if disturbance else None
    arm = TwoLinkArm(disturbance=model)
    assert arm.supports_float_path()
    step, acceleration = arm.float_functions()
    g = torch.Generator().manual_seed(3)
    for i in range(20):
        q, qd = random_state(1, torch.float64, seed=i)
        x = torch.cat([q, qd], 1)
        tau = torch.randn(1, 2, generator=g, dtype=torch.float64) * 50
        t, dt = 0.37 * i, 1e-3 * (1 + i % 3)
        # the generic, differentiable RK4 of base.py (tensors) is the reference, per step, to a few ulp: the
        # step's rounding is relative to |x| + dt |x'| (measured: <= 1 ulp of that over 2000 random
        # states), the acceleration's to its own size (measured: <= 36 ulp; the closed form divides by
        # det M, whose two products cancel in part)
        f64 = torch.float64
        eps = torch.finfo(f64).eps
        ref = rk4_step(arm, x, tau, torch.tensor([t], dtype=f64), torch.tensor([dt], dtype=f64), None)
        w = arm.disturbance_input(t, x)
        a = arm.acceleration(q, qd, tau, w)
        scale = x.abs() + dt * torch.cat([qd, a], 1).abs()
        got = torch.tensor([step(x[0].tolist(), tau[0].tolist(), t, dt)], dtype=torch.float64)
        assert bool(((got - ref).abs() <= 8 * eps * scale).all()), (got - ref) / scale / eps
        got_a = torch.tensor([acceleration(x[0].tolist(), tau[0].tolist(), t)], dtype=torch.float64)
        assert bool(((got_a - a).abs() <= 128 * eps * a.abs().max()).all()), (got_a - a) / a / eps


def test_float_path_reads_parameters_and_rejects_what_it_cannot_do():
    arm = TwoLinkArm(disturbance=Disturbance())
    x, u = [0.1, -0.2, 0.3, 0.4], [1.0, 2.0]
    before = arm.float_functions()[0](x, u, 0.0, 1e-3)
    arm.set_parameters(me=3.0)  # new coefficients: new functions see them, the cache is refreshed
    after = arm.float_functions()[0](x, u, 0.0, 1e-3)
    ref = arm.step(torch.tensor([x], dtype=torch.float64), torch.tensor([u], dtype=torch.float64), 0.0, 1e-3)
    assert before != after
    assert_close(torch.tensor([after], dtype=torch.float64), ref, rtol=1e-14, atol=1e-14)
    step, _ = arm.float_functions()
    with pytest.raises(ValueError, match="state"):
        step([math.nan, 0.0, 0.0, 0.0], u, 0.0, 1e-3)
    with pytest.raises(ValueError, match="u contains"):
        step(x, [math.inf, 0.0], 0.0, 1e-3)
    batched = TwoLinkArm()
    batched.set_parameters(me=torch.tensor([1.0, 2.0]))
    for plant in (batched, TwoLinkArm(integrator="semi_implicit_euler")):
        assert not plant.supports_float_path()
        with pytest.raises(ValueError, match="float path"):
            plant.float_functions()
