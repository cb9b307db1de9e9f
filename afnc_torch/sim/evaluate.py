"""Batched evaluation: a frozen-structure AFNC over a population of plants, in one run.

Each of B two-link arms (eq. 25) gets its own payload mass m_e, payload angle delta_e and disturbance
amplitude (a fraction of the paper's tau_d), and its own copy of the G-FNN consequents W, adapted by the
law (17) with the projection radius ||w_i(0)|| from the shared starting model. The structure (rules,
centres, widths) is frozen: no structure learning, so every plant runs the same controller as
:class:`~afnc_torch.control.afnc.AFNC` with ``learn=False`` would, and the desired trajectory (the paper's
ellipse) is shared, so the regressor Phi(z_bar_d) is computed once for all plants.

The controller :class:`FrozenAFNCBatch` follows the AFNC's block scheme exactly (the feed-forward
W^T Phi of a block of ``update_every`` steps in one matmul, the law integrated once per block with the
block's mean rate), batched over the plants. The block's mean rate is Phi^T R with Phi (L, N) shared by
all plants, so the law runs through the project's factored kernel
:func:`afnc_torch.adaptive.projected_step_factored` (eq. 17 from the feed-forward Phi W, R and the small
Gram matrix Phi Phi^T; one in-place scale-and-add pass over W, tested equal to ``projected_step``).
:func:`evaluate_population` runs the closed loop in groups of plants and streams the per-trial error
sums, so memory is O(B) whatever the duration. Library code: returns records, logs nothing.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor

from ..adaptive import projected_step_factored
from ..control import AdaptiveNetworkController, AFNCConfig, pd_gain_matrix
from ..network.gfnn import GFNN
from .simulate import desired_signals

__all__ = [
    "PopulationConfig",
    "RobotPopulationConfig",
    "robot_population_plant",
    "FrozenAFNCBatch",
    "EvaluationResult",
    "sample_population",
    "population_plant",
    "evaluate_population",
    "summarize",
    "QUANTILES",
]

QUANTILES = (0.0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0)
#: blocks between exact recomputations of ||w_i||^2 in :class:`FrozenAFNCBatch` (carried in between)
NORM_REFRESH = 16


@dataclasses.dataclass
class PopulationConfig:
    """The plant population of :func:`evaluate_population` (uniform draws); saved with ``asdict``.

    Attributes:
        arms: B, plants evaluated.
        me_range: mass of link 2 with its payload, kg (the paper's 2).
        delta_e_range_deg: payload angle delta_e, degrees (the paper's 30).
        disturbance_range: amplitude of tau_d as a fraction of the paper's 100 / 50 Nm.
        seed: the draws.
    """

    arms: int = 1024
    me_range: tuple[float, float] = (1.0, 4.0)
    delta_e_range_deg: tuple[float, float] = (0.0, 60.0)
    disturbance_range: tuple[float, float] = (0.0, 1.5)
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.arms, bool) or not isinstance(self.arms, int) or self.arms < 1:
            raise ValueError(f"PopulationConfig.arms must be a positive int, got {self.arms!r}")
        for name in ("me_range", "delta_e_range_deg", "disturbance_range"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 2 or not (math.isfinite(v[0]) and math.isfinite(v[1])) or v[0] > v[1]:
                raise ValueError(f"PopulationConfig.{name} must be a range (low, high), got {v!r}")
            setattr(self, name, v)
        if self.me_range[0] <= 0 or self.disturbance_range[0] < 0:
            raise ValueError("payload masses must be > 0 and disturbance fractions >= 0")


@dataclasses.dataclass
class RobotPopulationConfig:
    """The plant population of :func:`evaluate_population` on a robot (``afnc evaluate --robot``): the
    two-link arm's m_e and delta_e have no meaning on an m-joint arm, so each plant draws a point-mass
    payload at the tip (kg, the task families' range: 0 to the robot's rated payload,
    ``experiment.RATED_PAYLOAD``) and a factor on the robot config's disturbance tau_d; saved with
    ``asdict``.

    Attributes:
        arms: B, plants evaluated.
        payload_range: tip payload, kg (``--robot``'s default: 0 to the rated payload).
        disturbance_range: factor on the config's tau_d amplitude.
        seed: the draws.
    """

    arms: int = 1024
    payload_range: tuple[float, float] = (0.0, 0.0)
    disturbance_range: tuple[float, float] = (0.0, 1.5)
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.arms, bool) or not isinstance(self.arms, int) or self.arms < 1:
            raise ValueError(f"RobotPopulationConfig.arms must be a positive int, got {self.arms!r}")
        for name in ("payload_range", "disturbance_range"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 2 or not (math.isfinite(v[0]) and math.isfinite(v[1])) or v[0] > v[1] or v[0] < 0:
                raise ValueError(f"RobotPopulationConfig.{name} must be a range 0 <= low <= high, got {v!r}")
            setattr(self, name, v)


def sample_population(cfg: PopulationConfig | RobotPopulationConfig) -> dict[str, Tensor]:
    """Draw the per-plant parameters, each (B,) float64: {"me", "delta_e" (rad), "disturbance"} for a
    :class:`PopulationConfig`, {"payload" (kg), "disturbance"} for a :class:`RobotPopulationConfig`."""
    g = torch.Generator().manual_seed(cfg.seed)

    def draw(lo, hi):
        return lo + (hi - lo) * torch.rand(cfg.arms, generator=g, dtype=torch.float64)

    if isinstance(cfg, RobotPopulationConfig):
        return {"payload": draw(*cfg.payload_range), "disturbance": draw(*cfg.disturbance_range)}
    return {
        "me": draw(*cfg.me_range),
        "delta_e": torch.deg2rad(draw(*cfg.delta_e_range_deg)),
        "disturbance": draw(*cfg.disturbance_range),
    }


def population_plant(params: dict[str, Tensor], *, dtype: torch.dtype = torch.float64, device=None):
    """A batched :class:`~afnc_torch.plants.TwoLinkArm` with per-arm m_e, delta_e and disturbance scale."""
    from ..plants import TwoLinkArm
    from ..trajectories import Disturbance

    dist = Disturbance(scale=params["disturbance"], dtype=dtype, device=device)
    return TwoLinkArm(me=params["me"], delta_e=params["delta_e"], disturbance=dist).to(device=device)


def robot_population_plant(robot, params: dict[str, Tensor]):
    """A batched :class:`~afnc_torch.plants.SerialArm` of a robot config (``experiment.robot_config``):
    per-arm tip payload ``params["payload"]`` (kg) and the config's disturbance times
    ``params["disturbance"]``. Its buffers are float64; it computes in its inputs' dtype."""
    from ..trajectories import Disturbance
    from .experiment import load_arm

    d = robot.disturbance
    dist = Disturbance(d.amplitude, d.frequency, scale=d.scale * params["disturbance"].to(torch.float64))
    return load_arm(robot, payload=params["payload"].to(torch.float64), disturbance=dist,
                     integrator=robot.plant.integrator)


class FrozenAFNCBatch(AdaptiveNetworkController):
    """The AFNC (eq. 11) with frozen structure over B plants, one W per plant (eqs. 11, 14-17).

    tau_b = W_b^T Phi(z_bar_d) + PD term, and each W_b follows the law (17) with its own radii
    ``margin * ||w_i(0)||``. Driven like every controller (``start``, ``act``, ``update``), so
    :func:`afnc_torch.simulate` can run it too.

    Args:
        model: the G-FNN whose rules and W(0) every plant starts from (not modified).
        batch: B.
        K, G_hat: as :class:`~afnc_torch.control.afnc.AFNC`.
        config: an :class:`~afnc_torch.control.afnc_config.AFNCConfig`; its pd, kappa, Q_scale, margin,
            update_every and adapt are used (learning is off by construction).
        compile: run the law's per-column arithmetic through ``torch.compile`` (``compiled=True`` of
            :func:`~afnc_torch.adaptive.projected_step_factored`; the passes over W are the same).
    State: ``weight`` (B, N, m) with N = u*p (rule-major, eq. 3), ``bound`` (B, m). The weights are stored
    as ``weight_nbm`` (N, B, m) (``weight`` is a permuted view), so the feed-forward of a block is one
    matrix product over all plants, (L, N) @ (N, B*m), and the law's step one rank-L in-place update
    of that (N, B*m) matrix, W <- W diag(alpha) + Phi^T R'
    (:func:`~afnc_torch.adaptive.projected_step_factored`).
    ||w_i||^2 (the law's and :meth:`weight_norms`') is the kernel's own ``norm2`` of the new W, carried
    from block to block and computed exactly from W every ``NORM_REFRESH`` blocks and whenever
    ``weight_nbm`` is changed from outside (cached per tensor version).
    """

    name = "afnc_frozen_batch"

    def __init__(self, model: GFNN, batch: int, K: Tensor, G_hat: Tensor | None,
                 config: AFNCConfig | None = None, *, compile: bool = False) -> None:
        config = AFNCConfig() if config is None else config
        if not isinstance(config, AFNCConfig):
            raise TypeError(f"config must be an AFNCConfig, got {type(config).__name__}")
        if not isinstance(model, GFNN):
            raise TypeError(f"model must be a GFNN, got {type(model).__name__}")
        if config.pd not in ("torque", "inverse_gain"):
            raise ValueError(f"FrozenAFNCBatch supports pd='torque' or 'inverse_gain' (a regressor at the "
                             f"desired z_bar_d shared by all plants), not {config.pd!r}")
        super().__init__(K, pd=config.pd, G_hat=G_hat, kappa=config.kappa,
                         Q=config.Q_scale * torch.eye(K.shape[1], dtype=K.dtype, device=K.device),
                         margin=config.margin, update_every=config.update_every, adapt=config.adapt)
        r = (self.n + 1) * self.m
        if model.in_features != r or model.out_features != self.m:
            raise ValueError(f"model must be a GFNN with {r} inputs and {self.m} outputs")
        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be a positive int, got {batch!r}")
        self.config = config
        self.batch = batch
        self.policy = GFNN(r, self.m, order=model.order, normalize=model.normalize, dtype=K.dtype,
                           device=K.device)
        self.policy.load_state_dict({k: v.to(K.dtype) for k, v in model.state_dict().items()
                                     if isinstance(v, Tensor)})
        self.policy.requires_grad_(False)
        W0 = self.policy.weight.detach().reshape(-1, self.m)
        self.register_buffer("weight_nbm", W0.unsqueeze(1).expand(-1, batch, -1).clone())
        self.register_buffer("bound", (config.margin * W0.norm(dim=0)).expand(batch, -1).clone())
        self.law_cases = torch.zeros(4, self.m, dtype=torch.long, device=K.device)
        # phi below this is flushed to zero, as the AFNC does (1e-150 in float64); in float32 a
        # subnormal-free margin: subnormal operands slow every product by orders of magnitude
        self._flush = 1e-150 if K.dtype == torch.float64 else 1e-30
        self._compile = bool(compile)
        self._norm2_cache: tuple | None = None  # (weight tensor, its _version, ||w_i||^2 (B*m,))
        self._blocks = 0
        self._case_cols: Tensor | None = None
        self.register_buffer("_pb_pd_t", torch.cat([self.PB, self.pd_gain_T], 1).t().contiguous(),
                             persistent=False)
        self.register_buffer("_pd_t", self.pd_gain_T.t().contiguous(), persistent=False)

    @property
    def weight(self) -> Tensor:
        """W per plant, (B, N, m) (a view of ``weight_nbm``)."""
        return self.weight_nbm.permute(1, 0, 2)

    @weight.setter
    def weight(self, value: Tensor) -> None:
        self.weight_nbm = value.permute(1, 0, 2).contiguous()

    def _block(self, k: int) -> None:
        """Regressor (L, N), shared by every plant, and the feed-forward (B, L, m) of the block at k."""
        L = self.update_every
        self._k0 = k
        zd = self._zd[k:k + L]
        if self.policy.num_rules:
            phi = self.policy.regressor(zd)
            self._phi = phi.masked_fill(phi.abs() < self._flush, 0.0)
            N = self._phi.shape[1]
            self._ff = (self._phi @ self.weight_nbm.view(N, -1)).view(-1, self.batch, self.m)  # (L, B, m)
            self._gram = self._phi @ self._phi.t()  # (L, L)
        else:
            self._phi = None
            self._ff = zd.new_zeros(zd.shape[0], self.batch, self.m)
        self._R = zd.new_zeros(zd.shape[0], self.batch, self.m)

    def act(self, k: int, state: Tensor) -> Tensor:
        """tau (B, m) at step k from the states (B, m*n)."""
        if state.shape[0] != self.batch:
            raise ValueError(f"state has batch {state.shape[0]}, the controller {self.batch}")
        if k - self._k0 >= self.update_every or k < self._k0 or self._k0 < 0:
            self._block(k)
        i = k - self._k0
        e = self._xd[k] - state
        # products as (4, 4) @ (4, B), transposed: for a (B, 4) e (column-major, as the plant returns the
        # state) seven times faster than e @ (4, 4) with torch's CPU matmul; the same sums
        if self.adapt and self._phi is not None:
            both = (self._pb_pd_t @ e.t()).t()  # [e^T P b_i, PD term] per plant in one product
            self._R[i] = both[:, :self.m]
            return self._ff[i] + both[:, self.m:]
        return self._ff[i] + (self._pd_t @ e.t()).t()

    def update(self, k: int, state: Tensor, tau: Tensor, qdd: Tensor | None) -> None:
        """The law (17) over the block just finished, for every plant (nothing between block ends)."""
        if not self._block_end(k) or not self.adapt or self._phi is None:
            return
        n = k - self._k0 + 1
        N = self._phi.shape[1]
        # the block's mean rate of kappa Phi e^T P b_i is Phi^T R with R = kappa / n * [e_l^T P b_i];
        # every column w_i is projected separately, so all B*m columns go as one (N, B*m) matrix
        R = self._R[:n].view(n, -1) * (self.kappa / n)
        W = self.weight_nbm.view(N, -1)
        norm2 = self._norm2()
        res = projected_step_factored(W, self.bound.view(-1), self._phi[:n], R, n * self.dt,
                                      ff=self._ff[:n].view(n, -1), norm2=norm2, gram=self._gram[:n, :n],
                                      out=W, compiled=self._compile)
        if self._case_cols is None:  # bin of (case, output) per column
            self._case_cols = torch.arange(self.m, device=res.case.device).repeat(self.batch)
        self.law_cases += torch.bincount(res.case * self.m + self._case_cols,
                                         minlength=4 * self.m).view(4, self.m)
        # carry the kernel's ||w_i||^2 of the new W (equal to the exact one to rounding) to the next
        # block and to weight_norms; recompute it exactly every NORM_REFRESH blocks so that rounding
        # does not accumulate (the carried value enters the boundary test of eq. 17)
        self._blocks += 1
        if self._blocks % NORM_REFRESH:
            self._norm2_cache = (self.weight_nbm, self.weight_nbm._version, res.norm2)
        else:
            self._norm2_cache = None

    def _norm2(self) -> Tensor:
        """||w_i||^2 (B*m,) of the current W, exact (the sum over the N rows as one matrix product: an
        outer-dimension reduction with torch's norm is ten times slower on CPU); cached per W version."""
        W = self.weight_nbm
        c = self._norm2_cache
        if c is not None and c[0] is W and c[1] == W._version:
            return c[2]
        if W.shape[0] == 0:
            out = W.new_zeros(self.batch * self.m)
        else:
            flat = W.view(W.shape[0], -1)
            out = (W.new_ones(1, W.shape[0]) @ (flat * flat)).view(-1)
        self._norm2_cache = (W, W._version, out)
        return out

    def weight_norms(self) -> Tensor:
        """||w_i|| (B, m) per plant (exact; cached between changes of W, see ``_norm2``)."""
        return self._norm2().view(self.batch, self.m).sqrt()

    def stats(self) -> dict[str, Any]:
        return {"rules": self.policy.num_rules, "w_norm": self.weight_norms().amax(0),
                "bound": self.bound.amax(0)}

    def num_parameters(self) -> int:
        return self.weight[0].numel()


@dataclasses.dataclass
class EvaluationResult:
    """What :func:`evaluate_population` returns.

    Attributes:
        trial_rmse: (B, trials, m) per-plant per-trial RMSE of the joint positions (rad); inf for a plant
            whose state diverged (non-finite or |x| > 1e6) in or before that trial.
        params: the per-plant parameters (see :func:`sample_population`).
        max_norm_ratio: (B, m) max over blocks of ||w_i|| / bound_i (<= 1: the projection held).
        diverged: (B,) bool.
        steps: control steps per plant. wall_time: seconds of the closed loop (all groups).
        arm_steps_per_s: B * steps / wall_time.
    """

    trial_rmse: Tensor
    params: dict[str, Tensor]
    max_norm_ratio: Tensor
    diverged: Tensor
    steps: int
    wall_time: float
    arm_steps_per_s: float


def _trial_bounds(T: int, per: int) -> list[tuple[int, int]]:
    """Trial windows as :func:`afnc_torch.sim.simulate.trial_metrics` cuts them."""
    n_full, rest = divmod(T, per)
    bounds = [(i * per, (i + 1) * per) for i in range(n_full)]
    if rest and (rest >= per / 2 or n_full == 0):
        bounds.append((n_full * per, T))
    return bounds


@torch.no_grad()
def evaluate_population(
    model: GFNN,
    population: PopulationConfig | dict[str, Tensor],
    *,
    config: AFNCConfig | None = None,
    K2=(25.0, 25.0),
    K1=(7.0, 7.0),
    G_hat: Tensor | None = None,
    duration: float = 10.0,
    dt: float = 1e-3,
    trajectory=None,
    dtype: torch.dtype = torch.float32,
    device=None,
    group: int = 16384,
    compile: bool = False,
    callback: Callable[[int, int], None] | None = None,
    robot=None,
) -> EvaluationResult:
    """Run the frozen-structure AFNC over a population of plants (see the module doc).

    Args:
        model: the trained G-FNN (rules and W(0)).
        population: a :class:`PopulationConfig`, or the per-plant parameters themselves (dict of (B,)
            tensors "me", "delta_e" (rad), "disturbance").
        config: the controller settings (:class:`~afnc_torch.AFNCConfig`; ``learn`` ignored).
        K2, K1: PD-like gains (the paper's diag(25, 25), diag(7, 7)). G_hat: nominal input gain (m, m)
            in float64 (identity when None; see :class:`~afnc_torch.control.Controller`).
        duration, dt: seconds, control and integration step. trajectory: callable t -> (q, qd, qdd)
            (default the paper's ellipse). dtype: of the closed loop (float32 for throughput).
        group: plants simulated at once (memory and cache; 16384 was the fastest on a 2-core machine with
            32 MiB of L3, ahead of 8192); the result does not depend on it.
        compile: compile the law's kernel (see :class:`FrozenAFNCBatch`).
        callback: ``callback(done_arm_steps, total_arm_steps)`` once per block.
        robot: None (the two-link arm of eq. 25), or a robot config (``experiment.robot_config``): the
            plants are its :class:`~afnc_torch.plants.SerialArm` (:func:`robot_population_plant`; the
            population a :class:`RobotPopulationConfig` or {"payload", "disturbance"}), starting from
            its ``plant.initial_state``; the default trajectory is its path (m joints).
    Returns:
        :class:`EvaluationResult`.
    """
    from ..trajectories import EllipseTrajectory

    if robot is not None and robot.robot.name is None:
        raise ValueError("robot must be a robot config (experiment.robot_config), not the two-link default")
    if isinstance(population, (PopulationConfig, RobotPopulationConfig)):
        if isinstance(population, RobotPopulationConfig) != (robot is not None):
            raise TypeError("a robot needs a RobotPopulationConfig and the two-link arm a PopulationConfig")
        params = sample_population(population)
    else:
        params = population
    names = ("payload", "disturbance") if robot is not None else ("me", "delta_e", "disturbance")
    B = int(params[names[0]].shape[0]) if names[0] in params else 0
    for name in names:
        if name not in params or tuple(params[name].shape) != (B,):
            raise ValueError(f"population parameter {name!r} must have shape ({B},)")
    for name, v in (("duration", duration), ("dt", dt)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    if isinstance(group, bool) or not isinstance(group, int) or group < 1:
        raise ValueError(f"group must be a positive int, got {group!r}")
    config = AFNCConfig() if config is None else config
    if trajectory is None:
        if robot is None:
            trajectory = EllipseTrajectory(dtype=torch.float64)
        else:
            from .experiment import desired_trajectory

            trajectory = desired_trajectory(robot)
    T = int(round(duration / dt))
    if T < 1:
        raise ValueError(f"duration {duration} is shorter than one step of {dt}")
    K = pd_gain_matrix(K2, K1, dtype=torch.float64).to(dtype)
    G_hat = None if G_hat is None else G_hat.to(dtype)
    times = torch.arange(T, dtype=torch.float64) * dt
    desired = desired_signals(trajectory, times).to(dtype=dtype, device=device)
    times = times.to(dtype=dtype, device=device)
    per = max(1, int(round(1.0 / dt)))
    bounds = _trial_bounds(T, per)
    trial_of = torch.full((T,), -1, dtype=torch.long)
    for i, (a, b) in enumerate(bounds):
        trial_of[a:b] = i
    counts = torch.tensor([b - a for a, b in bounds], dtype=torch.float64)
    trial_list, time_list = trial_of.tolist(), times.tolist()  # Python scalars for the step loop
    m = 2 if robot is None else len(robot.trajectory.amplitude)
    x0 = (torch.zeros(2 * m, dtype=dtype, device=device) if robot is None
          else torch.tensor(robot.plant.initial_state, dtype=torch.float64).to(dtype=dtype, device=device))
    sq = torch.zeros(B, len(bounds), m, dtype=torch.float64)
    ratio = torch.zeros(B, m, dtype=torch.float64)
    diverged = torch.zeros(B, dtype=torch.bool)
    wall = 0.0
    for g0 in range(0, B, group):
        idx = slice(g0, min(B, g0 + group))
        nb = idx.stop - idx.start
        part = {k: v[idx] for k, v in params.items()}
        plant = (population_plant(part, dtype=dtype, device=device) if robot is None
                 else robot_population_plant(robot, part))
        ctrl = FrozenAFNCBatch(model, nb, K.to(device), G_hat, config, compile=compile).to(device)
        ctrl.start(times, desired, dt)
        state = x0.expand(nb, -1).clone()
        acc = torch.zeros(len(bounds), nb, m, dtype=dtype, device=device)
        alive = torch.ones(nb, dtype=torch.bool, device=device)
        r_max = torch.zeros(nb, m, dtype=dtype, device=device)
        t0 = time.perf_counter()
        L = ctrl.update_every
        for k in range(T):
            tau = ctrl.act(k, state)
            ctrl.update(k, state, tau, None)
            j = trial_list[k]
            if j >= 0:
                e = desired[k, :m] - state[:, :m]
                acc[j].addcmul_(e, e)
            state = plant.step(state, tau, time_list[k], dt)
            block_end = (k + 1) % L == 0 or k + 1 == T
            if block_end or not bool(torch.isfinite(state.sum())):
                bad = ~torch.isfinite(state).all(1) | (state.abs().amax(1) > 1e6)
                if bool(bad.any()):  # freeze a diverged plant at rest; its metrics become inf
                    alive &= ~bad
                    state = torch.where(bad.unsqueeze(1), x0.expand_as(state), state)
                    ctrl.weight_nbm = ctrl.weight_nbm.masked_fill(bad.view(1, -1, 1), 0.0)
            if block_end:
                tiny = torch.finfo(dtype).tiny
                r_max = torch.maximum(r_max, ctrl.weight_norms() / ctrl.bound.clamp_min(tiny))
                if callback is not None:
                    callback(g0 * T + nb * (k + 1), B * T)
        wall += time.perf_counter() - t0
        sq[idx] = acc.permute(1, 0, 2).double().cpu()
        ratio[idx] = r_max.double().cpu()
        diverged[idx] = ~alive.cpu()
    rmse = (sq / counts.view(1, -1, 1)).sqrt()
    rmse[diverged] = math.inf
    return EvaluationResult(rmse, params, ratio, diverged, T, wall, B * T / max(wall, 1e-12))


def summarize(result: EvaluationResult, *, threshold: float = 0.05, from_trial: int = 3,
              quantiles=QUANTILES) -> dict[str, Any]:
    """Quantiles (nearest rank) of the per-trial RMSE and the share of plants that meet ``threshold``
    (rad) in every trial from ``from_trial`` (1-based) on, for both joints.

    Returns:
        {"quantiles": list of q, "trial_quantiles": [trial][joint][q] (rad), "share_meeting": float, or
        None when the run has no trial ``from_trial`` (the metric does not exist then), "threshold",
        "from_trial", "trials", "plants", "diverged"}.
    """
    rmse = result.trial_rmse  # (B, trials, m)
    q = torch.tensor(quantiles, dtype=torch.float64)
    # nearest-rank quantiles: no interpolation, so diverged plants (inf) never turn a quantile into NaN
    tq = torch.quantile(rmse.permute(1, 2, 0), q, dim=-1, interpolation="nearest").permute(1, 2, 0)
    later = rmse[:, from_trial - 1:]
    share = float((later <= threshold).flatten(1).all(1).double().mean()) if later.shape[1] else None
    return {
        "quantiles": list(quantiles),
        "trial_quantiles": tq.tolist(),
        "share_meeting": share,
        "threshold": threshold,
        "from_trial": from_trial,
        "trials": int(rmse.shape[1]),
        "plants": int(rmse.shape[0]),
        "diverged": int(result.diverged.sum()),
    }
