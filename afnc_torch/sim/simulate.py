"""The closed loop of the paper's section 5 and its per-trial metrics. Returns records; logs nothing.

``simulate(plant, controller, trajectory, duration, dt)`` integrates

    tau_k = controller.act(k, x_k);  [z''_k = plant acceleration, if the controller asks];
    controller.update(k, x_k, tau_k, z''_k);  x_{k+1} = plant.step(x_k, tau_k, t_k, dt)

from ``initial_state`` (default zeros: the paper's q = q' = 0), with the torque held over each step
(zero-order hold) and the plant's own disturbance model (e.g. the paper's tau_d) evaluated inside its
integrator. A trial is one period of the desired trajectory (1 s for the paper's ellipse). For one plant
in float64 on the CPU the same loop runs in Python floats (``float_path``; the plant's
``float_functions()`` and the controller's ``act_float``), several times cheaper per step.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import time
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from ..control import Controller, defined_in

__all__ = ["SimulationRecord", "simulate", "trial_metrics", "desired_signals", "StopSimulation"]


class StopSimulation(Exception):  # noqa: N818 - a signal, like StopIteration, not an error
    """Raised by a ``trial_callback`` to end a run early (the same as the callback returning True): the
    run stops at the end of the trial just reported and :func:`simulate` returns the truncated record,
    with ``stopped_at`` set."""


@dataclasses.dataclass
class SimulationRecord:
    """Time series and metrics of one closed-loop run (B plants; B = 1 for the AFNC).

    Attributes:
        times: (T,) the control instants t_k = k dt.
        state: (T, B, m*n) x_k = [z, z'] at t_k (before the step's torque acts).
        error: (T, B, m*n) e_vec = x_d - x (eq. 6).
        torque: (T, B, m) the torque applied over [t_k, t_k + dt).
        desired: (T, (n+1) m) the desired [z_d, z_d', z_d''].
        block_times: (K,) times at the end of each learner/law block; rules (K,), w_norm (K, m) and
            bound (K, m) are the controller's rule count, ||w_i|| and radii there (empty for fixed
            controllers); law_case (K, m) the case of eq. (17) of each output's law step in the block
            (0 interior, 1 boundary inward, 2 boundary projected, 3 clipped, -1 no step: no rules yet, the
            law off, or, under the AFNC's "every_sample" W(0) policy and "filtered" reading, a block whose
            sample re-takes W(0));
            learner_case (K,) the learner's case (A-D, "first") of the block's sample ("" for none).
        trial_rmse, trial_max: (trials, B, m) per-trial RMSE and max |e| of the joint positions.
        trial_length: seconds per trial. wall_time: seconds. diverged_at: time of a non-finite state
            (None when the run stayed finite; the series then stop there).
        info: controller counters (law cases, learner cases, syncs); with a measurement model
            ``info["sensing"]`` (rejected readings), with an actuator ``info["actuation"]`` (limits,
            saturated steps).
        measured: (T, B, m*n) the state the controller saw (None without a measurement model: the true
            state ``state``).
    """

    times: Tensor
    state: Tensor
    error: Tensor
    torque: Tensor
    desired: Tensor
    block_times: Tensor
    rules: Tensor
    w_norm: Tensor
    bound: Tensor
    trial_rmse: Tensor
    trial_max: Tensor
    trial_length: float
    wall_time: float
    diverged_at: float | None = None
    info: dict = dataclasses.field(default_factory=dict)
    law_case: Tensor | None = None
    learner_case: list = dataclasses.field(default_factory=list)
    stopped_at: float | None = None
    measured: Tensor | None = None

    @property
    def steps(self) -> int:
        return int(self.times.shape[0])

    def max_norm_ratio(self) -> float:
        """max over blocks and outputs of ||w_i|| / bound_i (<= 1 means the projection held)."""
        if self.w_norm.numel() == 0:
            return float("nan")
        ratio = self.w_norm / self.bound.clamp_min(torch.finfo(self.bound.dtype).tiny)
        ratio = torch.where(self.bound > 0, ratio, torch.where(self.w_norm > 0, math.inf, 0.0))
        return float(ratio.max())


def desired_signals(trajectory, times: Tensor) -> Tensor:
    """[z_d, z_d', z_d''] (T, 3m) of a trajectory callable ``trajectory(t) -> (q, qd, qdd)``."""
    out = trajectory(times)
    if not isinstance(out, (tuple, list)) or len(out) < 3:
        raise TypeError("trajectory(t) must return (z_d, z_d', z_d'')")
    q, qd, qdd = (torch.as_tensor(x) for x in out[:3])
    return torch.cat([q, qd, qdd], dim=-1).to(times.dtype).reshape(times.shape[0], -1)


def trial_metrics(times: Tensor, error: Tensor, m: int, trial_length: float) -> tuple[Tensor, Tensor]:
    """Per-trial RMSE and max |e| of the positions: error (T, B, >= m) -> two (trials, B, m) tensors.

    Trials are consecutive windows of ``trial_length`` seconds from t = 0; a last partial trial counts
    when it covers at least half a trial (a run shorter than one trial gives one partial trial).
    """
    if trial_length <= 0:
        raise ValueError("trial_length must be > 0")
    T = times.shape[0]
    if T == 0:
        z = error.new_zeros(0, error.shape[1] if error.ndim > 1 else 1, m)
        return z, z
    dt = float(times[1] - times[0]) if T > 1 else 1.0
    per = max(1, int(round(trial_length / dt)))
    n_full, rest = divmod(T, per)
    bounds = [(i * per, (i + 1) * per) for i in range(n_full)]
    if rest and (rest >= per / 2 or n_full == 0):
        bounds.append((n_full * per, T))
    e = error[..., :m]
    rmse = torch.stack([e[a:b].square().mean(0).sqrt() for a, b in bounds])
    emax = torch.stack([e[a:b].abs().amax(0) for a, b in bounds])
    return rmse, emax


@torch.no_grad()
def simulate(
    plant,
    controller: Controller,
    trajectory,
    duration: float,
    dt: float,
    *,
    initial_state: Tensor | None = None,
    trial_length: float = 1.0,
    callback: Callable[[int, int], None] | None = None,
    callback_every: int = 100,
    trial_callback: Callable[[int, Tensor], bool | None] | None = None,
    num_threads: int | None = 1,
    float_path: bool | None = None,
    measurement=None,
    actuator=None,
    plant_events=None,
) -> SimulationRecord:
    """Run the closed loop for ``duration`` seconds at control step ``dt`` (see the module doc).

    Args:
        plant: a :class:`~afnc_torch.plants.CompanionSystem` (e.g. ``TwoLinkArm(disturbance=...)``) with
            ``step(state, tau, t, dt)``, ``acceleration(q, qd, tau, tau_d)`` and ``disturbance_input``.
        controller: a :class:`~afnc_torch.control.Controller`.
        trajectory: callable ``t (T,) -> (z_d, z_d', z_d'')``, each (T, m) (e.g. ``EllipseTrajectory``).
        duration, dt: seconds (> 0); T = round(duration / dt) control steps.
        initial_state: (B, m*n) (default zeros, B = 1), in the plant's dtype (float64).
        trial_length: seconds per trial for the metrics.
        callback: ``callback(k, T)`` every ``callback_every`` steps (a progress bar).
        trial_callback: ``trial_callback(i, rmse)`` at the end of each trial i (0-based), with that
            trial's RMSE per joint, rmse (B, m): exactly ``record.trial_rmse[i]`` (the same arithmetic on
            the same window, on both paths). Returning True (or raising :class:`StopSimulation`) stops
            the run there: the record then holds trials 0..i and ``stopped_at`` = the trial's end time
            (what a pruner needs, e.g. Optuna's ``trial.report`` / ``trial.should_prune``). A last
            partial trial that ``trial_metrics`` counts (and the trial in which a run diverged, if it
            counts) is reported after the loop, as is nothing else; a True returned at the last trial
            or after the loop changes nothing. Without it the loop does no per-trial work.
        num_threads: intra-op threads during the run (restored afterwards). The loop's tensors are tiny;
            with several threads a (10, 175) @ (175, 2) matmul took 24 ms instead of 4 us on a busy
            2-core machine (thread spin-up), so the default is 1. None leaves torch's setting.
        float_path: run the per-step work of one plant in Python floats (``controller.act_float``,
            ``plant.float_functions()``; the controller's update only at the steps it ``needs_update``,
            through its ``float_update()`` or with tensors): the same arithmetic in float64 without a
            dozen tensor operations per step. None (default): whenever B = 1, float64 on the CPU, and
            both plant and controller ``supports_float_path()``; False: always tensors; True: the float
            path or ValueError. A ``SerialArm``'s float path is Pinocchio's ABA per RK4 stage when
            Pinocchio is installed, else its forward dynamics generated as Python on floats; set
            ``plant.float_backend = "generated"`` or ``"pinocchio"`` to force one.

    Returns:
        :class:`SimulationRecord`.

    Raises:
        ValueError: non-positive duration or dt, an initial state of the wrong shape or with NaN/inf,
            ``float_path=True`` where the float path does not apply.
    """
    for name, v in (("duration", duration), ("dt", dt)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"{name} must be a positive finite number, got {v!r}")
    if not isinstance(controller, Controller):
        raise TypeError(f"controller must be an afnc_torch Controller, got {type(controller).__name__}")
    mn = plant.state_dim
    dtype = controller.K.dtype
    if initial_state is None:
        initial_state = torch.zeros(1, mn, dtype=dtype)
    if not isinstance(initial_state, Tensor) or initial_state.ndim != 2 or initial_state.shape[1] != mn:
        raise ValueError(f"initial_state must have shape (B, {mn})")
    if not bool(torch.isfinite(initial_state).all()):
        raise ValueError("initial_state contains NaN or inf")
    T = int(round(duration / dt))
    if T < 1:
        raise ValueError(f"duration {duration} is shorter than one step of {dt}")
    can_float = (
        initial_state.shape[0] == 1
        and dtype == torch.float64
        and initial_state.device.type == "cpu"
        and bool(getattr(plant, "supports_float_path", lambda: False)())
        and bool(getattr(controller, "supports_float_path", lambda: False)())
    )
    if float_path and not can_float:
        raise ValueError("float_path=True needs one plant (B = 1) in float64 on the CPU, and a plant and "
                         "controller that support it (supports_float_path())")
    use_float = can_float if float_path is None else bool(float_path)
    threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(int(num_threads))
    # the objects alive now (torch's modules: ~10^5) need no scanning by the collector during the loop;
    # a full collection of them costs tens of ms, a pause of 30 control steps (restored afterwards)
    frozen = not gc.get_freeze_count()
    if frozen:
        gc.freeze()
    sensed = measurement is not None or actuator is not None or bool(plant_events)
    saved = None
    if sensed:
        if initial_state.shape[0] != 1:
            raise ValueError("measurement, actuator and plant_events need one plant (B = 1)")
        if plant_events:
            saved = {k: v.clone() for k, v in plant.physical_parameters().items()}
    try:
        if sensed:
            return _run(plant, controller, trajectory, T, dt, initial_state, trial_length, callback,
                        callback_every, use_float, trial_callback,
                        sensed=(measurement, actuator, sorted(plant_events or [], key=lambda e: e[0])))
        return _run(plant, controller, trajectory, T, dt, initial_state, trial_length, callback,
                    callback_every, use_float, trial_callback)
    finally:
        if saved is not None:
            plant.set_parameters(**{k: v for k, v in saved.items() if k in _overridable(plant)})
        if frozen:
            gc.unfreeze()
        torch.set_num_threads(threads)


def _overridable(plant) -> tuple:
    from ..plants.two_link import OVERRIDABLE

    return OVERRIDABLE


def _stacked(rows: list, lists: bool, m: int, dtype: torch.dtype) -> Tensor:
    """The block record's rows (K, m): a stack of (m,) tensors, or (``lists``) of lists of m values in
    ``dtype`` (rows that came as tensors, from ``stats()``, keep theirs: the others follow it)."""
    if not rows:
        return torch.zeros(0, m, dtype=dtype)
    if not lists:
        return torch.stack(rows)
    kept = next((r.dtype for r in rows if isinstance(r, Tensor)), None)
    if kept is None:
        return torch.tensor(rows, dtype=dtype)
    return torch.stack([r if isinstance(r, Tensor) else torch.tensor(r, dtype=kept) for r in rows])


def _trial_window_rmse(desired: Tensor, states: Tensor, m: int) -> Tensor:
    """RMSE per joint of one trial's window, (per, B, m*n) states -> (B, m): the arithmetic of
    :func:`trial_metrics` (error = x_d - x, then the positions' root mean square over time)."""
    e = desired[:, None, : states.shape[-1]] - states
    return e[..., :m].square().mean(0).sqrt()


def _run(plant, controller, trajectory, T, dt, initial_state, trial_length, callback, callback_every,
         use_float=False, trial_callback=None, sensed=None):
    mn, m, dtype = plant.state_dim, plant.m, controller.K.dtype
    state = initial_state.to(dtype).clone()
    B = state.shape[0]
    times = torch.arange(T, dtype=dtype) * dt
    desired = desired_signals(trajectory, times)
    controller.start(times, desired, dt)
    states = torch.empty(T, B, mn, dtype=dtype)
    torques = torch.empty(T, B, m, dtype=dtype)
    block_t, rules, wn, bd, lc, lrc = [], [], [], [], [], []
    wants_stats = hasattr(controller, "policy")
    t0 = time.perf_counter()
    diverged = None
    k_end = T
    L = getattr(controller, "update_every", 100)
    stopped = None
    hook = None
    if trial_callback is not None:
        if trial_length <= 0:
            raise ValueError("trial_length must be > 0")
        per = max(1, int(round(trial_length / (dt if T > 1 else 1.0))))  # as trial_metrics windows

        def hook(k1: int, window_states: Tensor) -> bool:
            """Report the trial ending at step k1 (window_states: its (per, B, mn) states); True: stop."""
            i = k1 // per - 1
            rmse = _trial_window_rmse(desired[k1 - per: k1], window_states, m)
            hook.reported = i + 1
            try:
                return bool(trial_callback(i, rmse))
            except StopSimulation:
                return True

        hook.per, hook.reported = per, 0

    def record_block(k1: int) -> None:
        s = controller.stats()
        block_t.append(k1 * dt)
        rules.append(s["rules"])
        wn.append(s["w_norm"])
        bd.append(s["bound"])
        lc.append(s["law_case"] if "law_case" in s else torch.full((m,), -1, dtype=torch.long))
        lrc.append(s.get("learner_case", ""))

    # (block_values only where the class that defines it also defines stats: a subclass's own stats wins)
    values = getattr(controller, "block_values", None) if use_float and wants_stats else None
    if values is not None and defined_in(type(controller), "stats") is not defined_in(
            type(controller), "block_values"):
        values = None
    lists = values is not None  # (the float path's record as Python values: tensors once, at the end)

    def record_values(k1: int) -> None:
        v = values()
        if v is None:  # (a weight the values do not cover: the record of stats(), as record_block keeps it)
            s = controller.stats()
            v = (s["rules"], s["w_norm"], s["bound"], s.get("law_case"), s.get("learner_case", ""))
        block_t.append(k1 * dt)
        rules.append(v[0])
        wn.append(v[1])
        bd.append(v[2])
        lc.append(v[3] if v[3] is not None else [-1] * m)
        lrc.append(v[4])

    measured = None
    if sensed is not None:
        measured = torch.empty(T, B, mn, dtype=dtype)
        k_end, diverged, stopped = _run_sensed(plant, controller, T, dt, L, state, states, torques, measured,
                                               wants_stats, record_values if lists else record_block,
                                               callback, callback_every, hook, use_float, *sensed)
    elif use_float:
        k_end, diverged, stopped = _run_float(plant, controller, T, dt, L, state, states, torques,
                                              wants_stats, record_values if lists else record_block,
                                              callback, callback_every, hook)
    else:
        for k in range(T):
            t = k * dt
            tau = controller.act(k, state)
            qdd = None
            if controller.needs_acceleration(k):
                tau_d = plant.disturbance_input(t, state)
                qdd = plant.acceleration(state[:, : mn - m], state[:, mn - m:], tau, tau_d)
            controller.update(k, state, tau, qdd)
            states[k] = state
            torques[k] = tau
            try:
                state = plant.step(state, tau, t, dt)
            except ValueError:
                if bool(torch.isfinite(state).all()) and bool(torch.isfinite(tau).all()):
                    raise
                diverged, k_end = k * dt, k + 1
                break
            if (k + 1) % L == 0 or k + 1 == T:
                if not bool(torch.isfinite(state).all()) or float(state.abs().max()) > 1e6:
                    diverged = (k + 1) * dt
                    k_end = k + 1
                    break
                if wants_stats:
                    record_block(k + 1)
            if callback is not None and (k + 1) % callback_every == 0:
                callback(k + 1, T)
            if hook is not None and (k + 1) % hook.per == 0:
                if hook(k + 1, states[k + 1 - hook.per: k + 1]) and k + 1 < T:
                    stopped = k_end = k + 1
                    break
    wall = time.perf_counter() - t0
    times, states, torques, desired = times[:k_end], states[:k_end], torques[:k_end], desired[:k_end]
    error = desired[:, None, :mn] - states
    rmse, emax = trial_metrics(times, error, m, trial_length)
    if hook is not None:  # the trials the loop did not report: a last partial one, a diverged one
        for i in range(hook.reported, rmse.shape[0]):
            try:
                trial_callback(i, rmse[i])
            except StopSimulation:
                pass
    info = {}
    if sensed is not None:
        if sensed[0] is not None:
            info["sensing"] = sensed[0].info()
        if sensed[1] is not None:
            info["actuation"] = sensed[1].info()
        if sensed[2]:
            info["plant_events"] = [float(e[0]) for e in sensed[2]]
    if hasattr(controller, "law_cases"):
        info["law_cases"] = controller.law_cases.clone()
    if hasattr(controller, "learner_cases"):
        info["learner_cases"] = dict(controller.learner_cases)
        info["syncs"] = controller.syncs
    memory = getattr(controller, "memory", None)
    if memory is not None and hasattr(memory, "shortened"):  # (the AFNC's tracking memory: a diagnostic)
        info["memory_shortened"] = int(memory.shortened)
    return SimulationRecord(
        times=times,
        state=states,
        error=error,
        torque=torques,
        desired=desired,
        block_times=torch.tensor(block_t, dtype=dtype),
        rules=torch.tensor(rules, dtype=torch.long),
        w_norm=_stacked(wn, lists, m, dtype),
        bound=_stacked(bd, lists, m, dtype),
        trial_rmse=rmse,
        trial_max=emax,
        law_case=_stacked(lc, lists, m, torch.long),
        learner_case=lrc,
        trial_length=float(trial_length),
        wall_time=wall,
        diverged_at=diverged,
        info=info,
        stopped_at=None if stopped is None else stopped * dt,
        measured=None if measured is None else measured[:k_end],
    )


def _float_loop_functions(plant, controller, npdtype):
    """What both single-plant float loops call per step: ``(step, acceleration)`` of the plant's
    ``float_functions()``, the controller's ``act_float`` and ``needs_update``, and its ``float_update()``
    (None without one, or off float64: then :func:`_update_through_tensors`)."""
    act, needs_update = controller.act_float, controller.needs_update
    step, acceleration = plant.float_functions()
    getter = getattr(controller, "float_update", None)  # (update_float paired with update, or None)
    update_float = getter() if getter is not None and npdtype == np.float64 else None
    return step, acceleration, act, needs_update, update_float


def _update_through_tensors(controller, k, y, tau, t, x, acceleration, npdtype) -> None:
    """``controller.update`` on (1, ...) tensors of the float loop's values: y the state it saw, tau the
    torque, q'' = ``acceleration(x, tau, t)`` at the true state x (computed only where the controller
    needs it). Tensors through NumPy: the same float64 values, a third of torch.tensor's cost on a list."""
    qdd = None  # (tensors only where the controller learns or adapts)
    if controller.needs_acceleration(k):
        qdd = torch.from_numpy(np.array([acceleration(x, tau, t)], dtype=npdtype))
    controller.update(k, torch.from_numpy(np.array([y], dtype=npdtype)),
                      torch.from_numpy(np.array([tau], dtype=npdtype)), qdd)


def _trial_window(xs: list, k1: int, per: int, mn: int, dtype) -> Tensor:
    """The (per, 1, mn) states of the trial ending at step k1, from the float loop's flat list."""
    return torch.tensor(xs[(k1 - per) * mn:], dtype=dtype).view(per, 1, mn)


def _store(n: int, *pairs) -> None:
    """The float loop's flat lists into the record: for each (flat, out) the first n steps of ``out``
    (T, 1, width) from ``flat`` (n * width values)."""
    if n:
        for flat, out in pairs:
            out[:n, 0] = torch.tensor(flat, dtype=out.dtype).view(n, -1)


def _run_float(plant, controller, T, dt, L, state, states, torques, wants_stats, record_block, callback,
               callback_every, hook=None):
    """The loop of :func:`_run` for one plant in Python floats (see ``simulate(float_path=...)``): fills
    ``states``/``torques`` (T, 1, ...) and returns (k_end, diverged_at, stopped_at_step or None)."""
    dtype = states.dtype
    npdtype = torch.empty(0, dtype=dtype).numpy().dtype
    x = state[0].tolist()
    xs, us = [], []
    k_end, diverged, stopped = T, None, None
    per = hook.per if hook is not None else 0
    mn = states.shape[-1]
    step, acceleration, act, needs_update, update_float = _float_loop_functions(plant, controller, npdtype)
    isfinite = math.isfinite
    for k in range(T):
        t = k * dt
        tau = act(k, x)
        if needs_update(k):
            if update_float is not None:
                update_float(k, x, tau, t, acceleration)
            else:
                _update_through_tensors(controller, k, x, tau, t, x, acceleration, npdtype)
        xs.extend(x)  # flat lists: one object for the garbage collector to scan, not one per step
        us.extend(tau)
        try:
            x = step(x, tau, t, dt)
        except ValueError:
            if all(map(isfinite, x)) and all(map(isfinite, tau)):
                raise
            diverged, k_end = k * dt, k + 1
            break
        if (k + 1) % L == 0 or k + 1 == T:
            if not all(map(isfinite, x)) or max(map(abs, x)) > 1e6:
                diverged, k_end = (k + 1) * dt, k + 1
                break
            if wants_stats:
                record_block(k + 1)
        if callback is not None and (k + 1) % callback_every == 0:
            callback(k + 1, T)
        if hook is not None and (k + 1) % per == 0:
            if hook(k + 1, _trial_window(xs, k + 1, per, mn, dtype)) and k + 1 < T:
                stopped = k_end = k + 1
                break
    _store(len(xs) // mn, (xs, states), (us, torques))
    return k_end, diverged, stopped


def _run_sensed(plant, controller, T, dt, L, state, states, torques, measured, wants_stats, record_block,
                callback, callback_every, hook, use_float, measurement, actuator, events):
    """The loop of :func:`_run` with a measurement model, an actuator and/or plant events (one plant):
    the controller acts on the measured state, the plant steps the true one with the applied torque.
    Fills ``states`` (true), ``measured`` and ``torques`` (applied); returns as :func:`_run_float`."""
    dtype = states.dtype
    npdtype = torch.empty(0, dtype=dtype).numpy().dtype
    x = state[0].tolist()
    mn = states.shape[-1]
    xs, ms, us = [], [], []
    k_end, diverged, stopped = T, None, None
    per = hook.per if hook is not None else 0
    if measurement is not None:
        measurement.start(T)
    if use_float:
        step, acceleration, act, needs_update, update_float = _float_loop_functions(plant, controller,
                                                                                    npdtype)
    else:
        update_float = None

        def step(xl, u, t, h):
            out = plant.step(torch.tensor([xl], dtype=dtype), torch.tensor([u], dtype=dtype), t, h)
            return out[0].tolist()

        def acceleration(xl, u, t):
            st = torch.tensor([xl], dtype=dtype)
            tau_d = plant.disturbance_input(t, st)
            return plant.acceleration(st[:, : mn - plant.m], st[:, mn - plant.m:],
                                      torch.tensor([u], dtype=dtype), tau_d)[0].tolist()
    # the events' steps: (k, offset within the step or 0.0, fn)
    pending = []
    for t_e, fn in events:
        k_e = int(math.floor(t_e / dt + 1e-9))
        off = t_e - k_e * dt
        if abs(off) <= 1e-9 * dt:
            off = 0.0
        pending.append((k_e, off, fn, float(t_e)))
    isfinite = math.isfinite
    ei = 0
    k_next = pending[0][0] if pending else T  # (the next event's step: the event checks only there)
    measure = None if measurement is None else measurement.step_function()

    def true_acceleration(_s, u, tt):
        """The plant's acceleration at the true state of this step (the controller gets the measured)."""
        return acceleration(x, u, tt)

    for k in range(T):
        t = k * dt
        if k >= k_next:
            while ei < len(pending) and pending[ei][0] < k:  # (an event before the run's first step)
                pending[ei][2](plant)
                ei += 1
                if use_float:
                    step, acceleration = plant.float_functions()
            while ei < len(pending) and pending[ei][0] == k and pending[ei][1] == 0.0:
                pending[ei][2](plant)
                ei += 1
                if use_float:
                    step, acceleration = plant.float_functions()
        y = x if measure is None else measure(k, x)
        if use_float:
            tau = act(k, y)
        else:
            tau = controller.act(k, torch.tensor([y], dtype=dtype))[0].tolist()
        if actuator is not None:
            tau = actuator.apply(tau)
        if use_float and needs_update(k):
            if update_float is not None:
                update_float(k, y, tau, t, true_acceleration)
            else:
                _update_through_tensors(controller, k, y, tau, t, x, acceleration, npdtype)
        elif not use_float:
            qdd = None
            if controller.needs_acceleration(k):
                qdd = torch.tensor([acceleration(x, tau, t)], dtype=dtype)
            controller.update(k, torch.tensor([y], dtype=dtype), torch.tensor([tau], dtype=dtype), qdd)
        xs.extend(x)
        ms.extend(y)
        us.extend(tau)
        try:
            if k >= k_next and ei < len(pending) and pending[ei][0] == k:  # an event inside this step: split
                off, t_e = pending[ei][1], pending[ei][3]
                x = step(x, tau, t, t_e - t)  # (to the event's time, then from it to the step's end)
                while ei < len(pending) and pending[ei][0] == k and pending[ei][1] == off:
                    pending[ei][2](plant)
                    ei += 1
                if use_float:
                    step, acceleration = plant.float_functions()
                x = step(x, tau, t_e, (t + dt) - t_e)
            else:
                x = step(x, tau, t, dt)
        except ValueError:
            if all(map(isfinite, x)) and all(map(isfinite, tau)):
                raise
            diverged, k_end = k * dt, k + 1
            break
        if k >= k_next:
            k_next = pending[ei][0] if ei < len(pending) else T
        if (k + 1) % L == 0 or k + 1 == T:
            if not all(map(isfinite, x)) or max(map(abs, x)) > 1e6:
                diverged, k_end = (k + 1) * dt, k + 1
                break
            if wants_stats:
                record_block(k + 1)
        if callback is not None and (k + 1) % callback_every == 0:
            callback(k + 1, T)
        if hook is not None and (k + 1) % per == 0:
            if hook(k + 1, _trial_window(xs, k + 1, per, mn, dtype)) and k + 1 < T:
                stopped = k_end = k + 1
                break
    _store(len(xs) // mn, (xs, states), (ms, measured), (us, torques))
    return k_end, diverged, stopped
