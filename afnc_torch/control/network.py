"""Eq. (11), the learned feed-forward plus the PD-like term, for the controllers whose W follows the law.

:class:`AdaptiveNetworkController` holds what :class:`RBFController` (a fixed grid of rules) and
:class:`~afnc_torch.control.afnc.AFNC` (the G-FNN learned online) share: a policy network evaluated at the
desired z_bar_d, its weight W adapted by the law (17) once per block of ``update_every`` steps, and

    tau = alpha (tau_nom(z_bar_d) + sat(W^T Phi(z_bar_d))) + PD term            (eq. 11)

(alpha the :class:`~afnc_torch.control.supervisor.Supervisor`'s 0/1, sat the ``ff_limit`` saturation,
tau_nom the AFNC's nominal prior, the learned term and the prior off while its model gate is closed).

Every form of eq. (11) is here, beside its reference:

* **reference**, tensors: :meth:`AdaptiveNetworkController._block` (the block's regressor rows and
  feed-forward: torch's ``phi @ W``, the saturation, the prior and the gate) and
  :meth:`AdaptiveNetworkController.act` (per step: e, the supervisor, + PD);
* the block's NumPy branch inside ``_block`` (:func:`_block_product`, the saturation in place:
  tests/test_loop_fast_paths.py ``test_block_products_by_einsum_equal_torchs_products``,
  ``test_feedforward_saturation_in_numpy_equals_torch``; :func:`_desired_regressor`:
  ``test_desired_regressor_equals_the_network_regressor``);
* :meth:`AdaptiveNetworkController.act_float`: the per-step part in Python floats for any m, n
  (tests/test_simulate.py ``test_act_float_equals_act_at_every_step``, to the rounding of the sums, and
  ``test_float_path_equals_tensor_path`` for whole runs);
* :meth:`AdaptiveNetworkController._make_plan22`: the same for m = n = 2 written out (kept for its
  speed, see its docstring; tests/test_loop_fast_paths.py
  ``test_act_float_for_two_joints_equals_the_general_float_step``);
* :meth:`AdaptiveNetworkController._adapt_block`: the block's mean rate of eq. (14) handed to the law's
  block step :meth:`~afnc_torch.adaptive.law.AdaptiveLaw.step_rate`
  (``test_adapt_block_equals_the_tensor_rate_step``).
"""

from __future__ import annotations

import math
from operator import add, mul, sub
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..adaptive import AdaptiveLaw, fast_einsum
from ..adaptive.lyapunov import input_matrix, lyap
from ..network import GFNN, MATMUL_PAIRS, regressor_cpu
from .base import Controller
from .supervisor import Supervisor

__all__ = ["AdaptiveNetworkController", "RBFController"]


_count_nonzero = np.count_nonzero


def _block_product(spec: str, a: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """A small float64 product of the block (``"ij,jk->ik"``: Phi W; ``"ji,jk->ik"``: Phi^T R) by NumPy's
    einsum, or None where any entry is zero (the caller then takes torch's product). Torch's CPU product of
    these shapes sums each entry's terms in order from the first, einsum from 0.0 (measured bit for bit on
    both kernel sets, tests/test_loop_fast_paths.py): the sums agree except for the sign of a zero sum
    (einsum's 0.0 + -0.0), so a result without zeros is torch's, bit for bit."""
    out = fast_einsum(spec, a, b)
    return out if _count_nonzero(out) == out.size else None


def _desired_regressor(net: GFNN, zd: Tensor, x: np.ndarray) -> Tensor | None:
    """Phi(z_bar_d) (n, N) of desired-trajectory rows zd (n, r) with subnormal entries (< 1e-150) zeroed,
    as ``net.regressor(zd).masked_fill(|.| < 1e-150, 0)`` computes it, through the NumPy variant of the
    regressor (the same bits, :func:`~afnc_torch.network.regressor_cpu`) for float CPU tensors below the
    matrix-product branch; None where that does not apply (the caller takes ``net.regressor``). ``x``: the
    rows as a NumPy array, known finite."""
    c = net._parameters["centers"]
    if (not (zd.is_cpu and zd.dtype in (torch.float32, torch.float64) and zd.dtype == c.dtype)
            or net.normalize or zd.ndim != 2 or zd.shape[1] != net.in_features
            or zd.shape[0] * c.shape[0] >= MATMUL_PAIRS or c.requires_grad and torch.is_grad_enabled()):
        return None
    b = net._buffers
    xn = (x - b["input_offset"].numpy()) / b["input_scale"].numpy()
    phi = regressor_cpu(xn, c.detach().numpy(), net.sync_widths().numpy(), net.order)
    a = phi.numpy()
    a[np.abs(a) < 1e-150] = 0.0
    return phi


class AdaptiveNetworkController(Controller):
    """Shared machinery: tau = W^T Phi(z_bar_d) + PD, W adapted by the law (17) once per block."""

    def __init__(self, K: Tensor, *, pd: str, G_hat: Tensor | None, kappa: float, Q: Tensor | None,
                 margin: float, update_every: int, adapt: bool) -> None:
        super().__init__(K, pd=pd, G_hat=G_hat)
        if isinstance(update_every, bool) or not isinstance(update_every, int) or update_every < 1:
            raise ValueError(f"update_every must be a positive int, got {update_every!r}")
        mn = self.m * self.n
        Q = torch.eye(mn, dtype=K.dtype, device=K.device) if Q is None else Q.to(K.dtype)
        if Q.shape != (mn, mn):
            raise ValueError(f"Q must be ({mn}, {mn}), got {tuple(Q.shape)}")
        if not bool((torch.linalg.eigvalsh(0.5 * (Q + Q.t())) > 0).all()):
            raise ValueError("Q must be symmetric positive definite")
        P = lyap(self.A, Q)
        self.register_buffer("P", P)
        self.register_buffer("PB", P @ input_matrix(self.G_hat, self.n))
        self.kappa = float(kappa)
        self.margin = float(margin)
        self.update_every = update_every
        self.adapt = bool(adapt)
        self._k0 = -1
        # the block's regressor rows and feed-forward (the properties _phi and _ff): tensors, or made from
        # the float path's NumPy arrays when first read (that path needs no tensor per block)
        self._phi_t: Tensor | None = None
        self._phi_lazy: tuple | None = None  # (the regressor cache, the first row, the rows) or None
        self._ff_t: Tensor | None = None
        self._ff_np: np.ndarray | None = None
        self._R: Tensor | None = None
        self._R_rows: list | None = None  # the float path's e^T P b_i rows of the block
        self._phi_cache: Tensor | None = None
        self._phi_cache_np: tuple | None = None  # (the cache, its NumPy view: float64 on the CPU, else None)
        self._phi_np: np.ndarray | None = None  # (the block's rows of it, or None)
        self._phi_c0 = 0
        self._phi_chunk = 0  # rows of the last fill (regressor_chunk_first, doubled per refill)
        self._phi_key: tuple = ()
        self._ff_rows: list | None = None
        self._PB_cols: list | None = None
        self._plan22: tuple | None = None
        self._plan_wide: tuple | bool | None = None
        self._w_views: tuple | None = None  # the policy weight's views (_weight_views)
        self._rate_buf: tuple | None = None  # (the law's block rate buffer, its NumPy view)
        self._ff_limit_np: tuple | None = None  # (_ff_limit, its version, its NumPy view, the negated)
        self.law_cases = torch.zeros(4, self.m, dtype=torch.long)
        self._counts_view: tuple | None = None  # (law_cases, its NumPy view)
        self._zd_view: tuple | None = None  # (the desired trajectory, its NumPy view or None)
        self._last_case: Tensor | list | None = None  # case of eq. (17) per output at the last law step
        self._ff_limit: Tensor | None = None  # (m,) saturation of the learned feed-forward (None: none)
        self._prior_ff: Tensor | None = None  # (T, m) tau_nom(z_bar_d) added to it (AFNC's prior; None: none)
        self._gate_open = True  # False: the feed-forward (prior too) off, PD alone (AFNC's model gate)
        self.guard: Supervisor | None = None  # the envelope supervisor (AFNC), None: none

    # the network the controller evaluates (its weight is adapted by self.law)
    policy: GFNN
    law: AdaptiveLaw

    @property
    def _phi(self) -> Tensor | None:
        """Phi(z_bar_d) (L, N) of the current block's steps (None: no rules), a view of the regressor
        cache."""
        phi = self._phi_t
        if phi is None and self._phi_lazy is not None:
            c, i, n = self._phi_lazy
            phi = self.__dict__["_phi_t"] = c[i:i + n]
        return phi

    @_phi.setter
    def _phi(self, value: Tensor | None) -> None:
        d = self.__dict__
        d["_phi_t"], d["_phi_lazy"] = value, None

    @property
    def _ff(self) -> Tensor | None:
        """The block's learned feed-forward W^T Phi (L, m) (saturated), a tensor (over the float path's
        NumPy array when that made it)."""
        ff = self._ff_t
        if ff is None and self._ff_np is not None:
            ff = self.__dict__["_ff_t"] = torch.from_numpy(self._ff_np)
        return ff

    @_ff.setter
    def _ff(self, value: Tensor | None) -> None:
        d = self.__dict__
        d["_ff_t"], d["_ff_np"], d["_ff_rows"] = value, None, None

    def _block(self, k: int) -> None:
        """Regressor and feed-forward for the block starting at step k (one batched call each): the
        reference of eq. (11)'s feed-forward, sat(W^T Phi(z_bar_d)) (+ the prior, or zero while the gate
        is closed), torch's product, or its bits by NumPy for a float64 CPU block (:func:`_block_product`)."""
        L = self.update_every
        d = self.__dict__  # (plain attributes written directly: this runs once per block, see _PLAIN_ATTRS)
        d["_k0"] = k
        rows = max(0, min(L, self._steps - k))  # (the block's steps: the rows of _zd[k:k + L])
        net = self._modules["policy"]  # (direct access: Module.__getattr__ is slow once per block)
        u = net._parameters["centers"].shape[0]
        if u and self.pd == "model":  # filled step by step in act (state dependent)
            d["_phi_t"], d["_phi_lazy"] = self._zd.new_zeros(rows, u * net.num_terms), None
            d["_ff_t"] = d["_ff_np"] = d["_phi_np"] = None
        elif u:
            views = self._weight_views()
            phi = pn = None
            c = self._regressor_rows(k, rows, tensor=False)  # (the cache; its block rows from i)
            i = k - self._phi_c0
            pc = self._phi_cache_np  # (the cache's NumPy view: float64 on the CPU, no autograd)
            wn = None if views is None or pc is None or pc[0] is not c or pc[1] is None else views[1]
            ff = None
            if wn is not None and wn.dtype == np.float64:
                d["_phi_t"], d["_phi_lazy"] = None, (c, i, rows)  # (the tensor rows where read: _phi)
                pn = d["_phi_np"] = pc[1][i:i + rows]
                ff = _block_product("ij,jk->ik", pn, wn)  # (Phi W: torch's bits, or None)
            else:
                d["_phi_np"] = None
            if ff is None:
                phi = c[i:i + rows]  # (L, N)
                d["_phi_t"], d["_phi_lazy"] = phi, None
                W = net._parameters["weight"].detach().view(-1, self.m) if views is None else views[0]
                ff = phi @ W  # (L, m)
                a = None
            else:
                a = ff  # (the product's NumPy array)
            lim = self._ff_limit
            if lim is not None:  # the saturation of the learned term (AFNC, ``ff_limit``)
                lims = None
                if a is not None or (ff.is_cpu and ff.dtype == torch.float64 and not ff.requires_grad):
                    lims = self._ff_limit_np
                    if lims is None or lims[0] is not lim or lims[1] != lim._version:
                        lims = None
                        if lim.is_cpu and lim.dtype == torch.float64:
                            lv = lim.numpy()
                            lims = self._ff_limit_np = (lim, lim._version, lv, -lv)
                if lims is not None:
                    if a is None:
                        a = ff.numpy()  # (the same elementwise minimum and maximum, in place in NumPy)
                    np.minimum(a, lims[2], out=a)
                    np.maximum(a, lims[3], out=a)
                else:
                    if not isinstance(ff, Tensor):  # (the NumPy product with a limit NumPy does not take)
                        ff = torch.from_numpy(ff)
                    ff = torch.maximum(torch.minimum(ff, lim), -lim)
            if a is not None and not isinstance(ff, Tensor):  # (NumPy: a tensor only where one reads _ff)
                d["_ff_t"], d["_ff_np"] = None, a
            else:
                d["_ff_t"], d["_ff_np"] = ff, None
        else:
            d["_phi_t"] = d["_phi_lazy"] = d["_phi_np"] = d["_ff_np"] = None
            d["_ff_t"] = self._zd.new_zeros(rows, self.m)
        d["_R"] = None  # the tensor path's e^T P b_i rows of the block, allocated by act on first use
        d["_R_rows"] = None
        d["_ff_rows"] = None
        if not self._gate_open:  # the model gate: PD alone, the reference of the guarantee (no prior either)
            self._ff = torch.zeros_like(self._ff)
        elif self._prior_ff is not None:  # the nominal arm's torque on the desired path (not saturated)
            self._ff = self._ff + self._prior_ff[k:k + self._ff.shape[0]]

    def _R_block(self) -> Tensor:
        """The tensor path's (L, m) rows e^T P b_i of the block (zeros until act writes them)."""
        R = self._R
        if R is None:
            R = self._R = self._phi.new_zeros(self._phi.shape[0], self.m)
        return R

    def start(self, times: Tensor, desired: Tensor, dt: float) -> None:
        super().start(times, desired, dt)
        self._phi_cache = None  # a new desired trajectory
        self._PB_cols = None
        self._plan22 = None  # (act_float's constants, built at the first step; False: not m = n = 2)
        self._plan_wide = None  # (the same for m >= wide_from; False: fewer joints)
        self._k0 = -1
        if self.guard is not None:
            self.guard.reset()

    #: control steps of Phi(z_bar_d) computed at once (the regressor depends only on the desired
    #: trajectory and the rules; recomputed when the rules or the input scaling change). Each row is
    #: computed on its own (the same bits for any chunk), as long as the chunk stays below the regressor's
    #: matrix-product branch (``gfnn.MATMUL_PAIRS`` sample-rule pairs): else as many steps as stay below
    #: it, at least ``regressor_chunk_small``. (1000 steps: a recomputation costs little more than one of
    #: 200, and the default loop's 50 a run become 10 plus one per rule change: ~1 us per step less.)
    regressor_chunk = 1000
    regressor_chunk_small = 50
    #: rows computed at the first fill after the rules or the scaling changed; each refill under the same
    #: rules doubles it, up to ``regressor_chunk``. While the learner edits the structure (every few blocks
    #: early in a run, on a robot all run long), a full chunk is mostly thrown away at the next edit: on the
    #: Panda's default run this computes 7,600 rows instead of 83,000 (25 -> 6 us per step), on the paper's
    #: arm (a few edits, then none) as many refills as before plus a handful. The rows are the same bits.
    regressor_chunk_first = 40

    def _regressor_rows(self, k: int, n: int, tensor: bool = True) -> Tensor:
        """Phi(z_bar_d) (n, N) of steps k..k+n-1, from a cache of ``regressor_chunk`` steps (``tensor=False``:
        the cache itself, whose rows ``k - self._phi_c0`` on are these)."""
        net = self._modules["policy"]
        b = net._buffers  # (direct access: Module.__getattr__ is slow once per block)
        t0, t1, t2, t3 = net._parameters["centers"], net.sync_widths(), b["input_offset"], b["input_scale"]
        old = self._phi_key
        c = self._phi_cache
        if (c is None or k < self._phi_c0 or k + n > self._phi_c0 + c.shape[0] or len(old) != 8
                or not (t0 is old[0] and t1 is old[1] and t2 is old[2] and t3 is old[3])
                or t0._version != old[4] or t1._version != old[5] or t2._version != old[6]
                or t3._version != old[7]):
            key = (t0, t1, t2, t3, t0._version, t1._version, t2._version, t3._version)
            same = (len(old) == 8 and t0 is old[0] and t1 is old[1] and t2 is old[2] and t3 is old[3]
                    and key[4:] == old[4:])  # a refill under the same rules: the chunk grows
            last = self._phi_chunk
            chunk = (min(self.regressor_chunk, 2 * last) if same and last
                     else min(self.regressor_chunk, self.regressor_chunk_first))
            self._phi_chunk = chunk
            if chunk * t0.shape[0] >= MATMUL_PAIRS:
                chunk = max(self.regressor_chunk_small, (MATMUL_PAIRS - 1) // t0.shape[0])
            rows = slice(k, k + max(n, chunk))
            zd = self._zd[rows]
            zv = self._zd_view
            if zv is None or zv[0] is not self._zd:  # the desired trajectory as NumPy, checked once a run
                z = self._zd
                ok = z.is_cpu and z.dtype in (torch.float32, torch.float64) and z.ndim == 2
                zv = self._zd_view = (z, z.numpy() if ok and bool(np.isfinite(z.numpy()).all()) else None)
            phi = None if zv[1] is None else _desired_regressor(net, zd, zv[1][rows])
            if phi is None:
                phi = net.regressor(zd)
                # far-away rules fire at subnormal levels, which slow every matmul by orders of magnitude
                phi = phi.masked_fill(phi.abs() < 1e-150, 0.0)
            self._phi_cache = c = phi
            self._phi_cache_np = (phi, phi.numpy() if phi.is_cpu and phi.dtype == torch.float64
                                  and not phi.requires_grad else None)
            self._phi_c0, self._phi_key = k, key
        if not tensor:
            return c
        i = k - self._phi_c0
        return c[i:i + n]

    def act(self, k: int, state: Tensor) -> Tensor:
        if k - self._k0 >= self.update_every or k < self._k0 or self._k0 < 0:
            self._block(k)
        i = k - self._k0
        e = self._xd[k] - state
        if self.pd == "model" and self._phi is not None:
            # eq. (7) with the learned inverse model: u = W^T Phi([z; z_d^(n) + K e]) (no separate PD term)
            mn = self.m * self.n
            x = torch.cat([state, self._zd[k:k + 1, mn:] + e @ self.K_T], dim=-1)
            phi = self.policy.regressor(x)
            self._phi[i] = phi[0]
            if self.adapt:
                self._R_block()[i] = (e @ self.PB)[0]
            return phi @ self.policy.weight.detach().view(-1, self.m)
        if self.adapt and self._phi is not None:
            self._R_block()[i] = (e @ self.PB)[0]  # e^T P b_i, for the law at the block's end
        ff = self._ff[i]
        if self.guard is not None:
            alpha = self.guard.alpha(k * self.dt, e[0].tolist())
            if alpha != 1.0:
                ff = ff * alpha
        return ff + e @ self.pd_gain_T

    def act_float(self, k: int, state: list[float]) -> list[float]:
        # (the arithmetic of _float_error and _float_torque, with the float copies and attributes read
        # once into locals: this runs at every control step)
        k0 = self._k0
        if k - k0 >= self.update_every or k < k0 or k0 < 0:
            self._block(k)
            k0 = self._k0
        plan = self._plan22
        if plan is None or (plan is not False and plan[0] is not self.guard):
            plan = self._plan22 = self._make_plan22() if self.m == 2 and self.n == 2 else False
        if plan is not False:
            return plan[4](k, k0, state)  # (the written-out step: see _make_plan22)
        wide = self._plan_wide
        if wide is None or (wide is not False and wide[0] is not self.guard):
            wide = self._plan_wide = self._make_plan_wide()
        if wide is not False:
            return self._act_float_wide(k, k0, state, wide)
        xd = self._xd_rows
        e = self._float_error(k, state) if xd is None else list(map(sub, xd[k], state))
        if self.adapt and (self._phi_lazy is not None or self._phi_t is not None):  # (rules: _phi, unmade)
            rows = self._R_rows
            if rows is None:
                rows = self._R_rows = []
            cols = self._PB_cols
            if cols is None:
                cols = self._PB_cols = self.PB.t().tolist()  # (m, m*n), once per run
            rows.append([sum(map(mul, col, e)) for col in cols])
        ffr = self._ff_rows
        if ffr is None:
            ffr = self._ff_rows = self._ff_np.tolist() if self._ff_np is not None else self._ff.tolist()
        ff = ffr[k - k0]
        guard = self.guard
        if guard is not None:
            alpha = guard.alpha(k * self.dt, e)
            if alpha != 1.0:
                ff = [f * alpha for f in ff]
        return list(map(add, ff, [sum(map(mul, row, e)) for row in self._gain_rows]))

    #: the fewest joints for which :meth:`act_float` runs :meth:`_act_float_wide` (below: the general
    #: float step, whose Python sums are cheaper for short vectors)
    wide_from = 3

    def _make_plan_wide(self) -> tuple | bool:
        """The per-run constants of :meth:`_act_float_wide` (m >= ``wide_from``; else False): (the supervisor,
        the desired states (T, m*n), C = [P B | K_pd^T | P^T] (m*n, 2m (+ m*n with a supervisor)), m), as
        float64 NumPy arrays."""
        if self.m < self.wide_from:
            return False
        guard = self.guard
        f64 = np.float64
        parts = [np.array(self.PB.tolist(), dtype=f64), np.array(self.pd_gain_T.tolist(), dtype=f64)]
        if guard is not None:
            parts.append(np.array(guard.P, dtype=f64).T)
        return (guard, np.array(self._xd.tolist(), dtype=f64), np.ascontiguousarray(np.concatenate(parts, 1)),
                self.m)

    def _act_float_wide(self, k: int, k0: int, state: list[float], plan: tuple) -> list[float]:
        """:meth:`act_float` for m >= ``wide_from`` joints: the general float step's arithmetic on NumPy
        vectors, bit for bit. e = x_d - x elementwise; the dot products e^T P b_i (the law's rows), K_pd e
        and P e (the supervisor's V = e^T P e) as one ``einsum("i,ij->j", e, C)``, which sums each column's
        terms in order from the first row, as ``sum(map(mul, col, e))`` does (NumPy's kernel runs along j;
        a single column would take its dot-product kernel instead, whose order differs: C has at least 2m
        columns); V's last sum over the m*n terms in Python, and the torque ff + K_pd e on the floats (the
        block's feed-forward rows as lists, one IEEE addition per joint as NumPy's). The reference is the
        general float step (tests/test_wide_paths.py ``test_act_float_wide_equals_the_general_float_step``,
        with and without a trip of the supervisor), ~3x faster on the Panda (m = 7)."""
        guard, xd, C, m = plan
        x = np.array(state, dtype=np.float64)
        self.__dict__["_state_array"] = (k, state, x)  # (the same array for this step's update: see there)
        e = xd[k] - x
        out = fast_einsum("i,ij->j", e, C)
        o = out.tolist()  # (once: the law's row and the supervisor's P e read its floats)
        if self.adapt and (self._phi_lazy is not None or self._phi_t is not None):  # (rules: _phi, unmade)
            rows = self._R_rows
            if rows is None:
                rows = self.__dict__["_R_rows"] = []
            rows.append(o[:m])
        ffr = self._ff_rows
        if ffr is None:  # (the block's rows as floats: the sums below are float64's, as NumPy's would be)
            fa = self._ff_np  # (the block's NumPy product where the float path made one)
            ffr = self.__dict__["_ff_rows"] = fa.tolist() if fa is not None else self._ff.tolist()
        ff = ffr[k - k0]
        if guard is not None:
            alpha = 0.0
            if guard.trip_time is None:  # Supervisor.alpha_of_value inline: V = e^T (P e), the same sums
                t = k * self.dt
                if sum(map(mul, e.tolist(), o[2 * m:])) <= (guard.v_early if t < guard.armed_from
                                                             else guard.v_late):
                    alpha = 1.0
                else:
                    guard.trip_time = t
            if alpha != 1.0:
                ff = [f * alpha for f in ff]
        return list(map(add, ff, o[m:2 * m]))  # (ff + K_pd e elementwise: one IEEE addition each)

    def _make_plan22(self) -> tuple:
        """The per-run plan of :meth:`act_float` for m = n = 2 (the two-link arm): (the supervisor, the
        desired states' float rows, the columns of P B, the PD gain rows, the supervisor's P rows, flat, and
        the step itself, ``act22(k, k0, state)``, a function over these constants, which :meth:`act_float`
        calls).

        The step is the same float arithmetic as the general one, written out: every dot product of four
        terms summed from 0.0 left to right, as ``sum(map(mul, row, e))`` sums them (CPython before 3.12;
        from 3.12 ``sum`` compensates its rounding, this does not). Its reference is the general float step
        below the plan check in :meth:`act_float` (itself the float form of :meth:`act`);
        tests/test_loop_fast_paths.py ``test_act_float_for_two_joints_equals_the_general_float_step``
        compares the two, and both with sums written out. Kept as a hand copy for its speed (issue 23,
        measured with ``benchmarks/closed_loop_ab.py --baseline`` against main before the layout work, one
        set of 10 pairs on the shared 2-core machine): the general step alone (this copy removed) is
        bit-identical (``closed_loop_identity.py`` exit 0) but runs the default loop at a median per-pair
        ratio of 0.92 (min 54.1 against 47.2 us per step), beyond the 5 % allowed; with this copy the ratio
        is 1.04."""
        if self._xd_rows is None:
            self._xd_rows = self._xd.tolist()
            self._gain_rows = self.pd_gain_T.t().tolist()
        if self._PB_cols is None:
            self._PB_cols = self.PB.t().tolist()
        guard = self.guard
        flat = [v for rows in (self._PB_cols, self._gain_rows) for row in rows for v in row]
        P = None if guard is None else tuple(v for row in guard.P for v in row)
        xd_rows, dt, d = self._xd_rows, self.dt, self.__dict__
        a0, a1, a2, a3, b0, b1, b2, b3, g0, g1, g2, g3, h0, h1, h2, h3 = flat
        p0, p1, p2, p3, p4, p5, p6, p7, p8, p9, p10, p11, p12, p13, p14, p15 = [0.0] * 16 if P is None else P

        def act22(k: int, k0: int, state: list[float]) -> list[float]:
            # (the plan's constants as the function's own: no tuple unpacked and no entry of P indexed per
            # step; the same operations in the same order as the general step's sums)
            d0, d1, d2, d3 = xd_rows[k]
            s0, s1, s2, s3 = state
            e0, e1, e2, e3 = d0 - s0, d1 - s1, d2 - s2, d3 - s3
            if self.adapt and (self._phi_lazy is not None or self._phi_t is not None):  # (rules: _phi)
                rows = self._R_rows
                if rows is None:
                    rows = d["_R_rows"] = []
                rows.append([0.0 + a0 * e0 + a1 * e1 + a2 * e2 + a3 * e3,
                             0.0 + b0 * e0 + b1 * e1 + b2 * e2 + b3 * e3])
            ffr = self._ff_rows
            if ffr is None:
                fa = self._ff_np  # (the block's NumPy product where the float path made one: no torch call)
                ffr = d["_ff_rows"] = fa.tolist() if fa is not None else self._ff.tolist()
            f0, f1 = ffr[k - k0]
            if guard is not None:
                if guard.trip_time is None:  # Supervisor.alpha's V = e^T P e, the same sums
                    v = (0.0 + e0 * (0.0 + p0 * e0 + p1 * e1 + p2 * e2 + p3 * e3)
                         + e1 * (0.0 + p4 * e0 + p5 * e1 + p6 * e2 + p7 * e3)
                         + e2 * (0.0 + p8 * e0 + p9 * e1 + p10 * e2 + p11 * e3)
                         + e3 * (0.0 + p12 * e0 + p13 * e1 + p14 * e2 + p15 * e3))
                    t = k * dt  # (Supervisor.alpha_of_value inline)
                    if not v <= (guard.v_early if t < guard.armed_from else guard.v_late):
                        guard.trip_time = t
                        f0, f1 = f0 * 0.0, f1 * 0.0
                else:
                    f0, f1 = f0 * 0.0, f1 * 0.0
            return [f0 + (0.0 + g0 * e0 + g1 * e1 + g2 * e2 + g3 * e3),
                    f1 + (0.0 + h0 * e0 + h1 * e1 + h2 * e2 + h3 * e3)]

        return (guard, self._xd_rows, tuple(flat), P, act22)

    def _adapt_block(self, k: int) -> None:
        """Integrate the law over the block just finished (steps k0..k): the mean rate times its length."""
        if not self.adapt or (self._phi_t is None and self._phi_lazy is None):  # (no rules: no law step)
            return
        n = k - self._k0 + 1
        rows = self._R_rows
        pn = self._phi_np if rows is not None else None
        if pn is not None:  # the float path filled the block's rows; a float64 CPU block (see _block)
            rows = rows if len(rows) == n else rows[:n]
            Rn = np.array(rows, dtype=np.float64)
            G = _block_product("ji,jk->ik", pn if pn.shape[0] == n else pn[:n], Rn)  # (Phi^T R)
            if G is None:  # (a zero entry: torch's product, for its sign of zero)
                phi = self._phi
                phi = phi if phi.shape[0] == n else phi[:n]
                G = (phi.t() @ torch.from_numpy(Rn)).numpy()
            buf = self._rate_buf  # (a torch-allocated buffer kept from block to block, as empty_like gives)
            if buf is None or buf[1].shape != G.shape:
                t = torch.empty(G.shape, dtype=torch.float64)
                buf = self.__dict__["_rate_buf"] = (t, t.numpy())
            rate = buf[1]
            np.multiply(self.kappa / n, G, out=rate)
        else:
            phi = self._phi
            phi = phi if phi.shape[0] == n else phi[:n]  # (the same view either way)
            if rows is not None:  # the float path filled the block's rows
                rows = rows if len(rows) == n else rows[:n]
                if phi.is_cpu and phi.dtype == torch.float64:  # (the values and layout of torch.tensor's)
                    R = torch.from_numpy(np.array(rows, dtype=np.float64))
                else:
                    R = torch.tensor(rows, dtype=phi.dtype, device=phi.device)
            else:
                R = self._R_block()[:n]
            G = phi.t() @ R
            if G.is_cpu and G.dtype == torch.float64 and not G.requires_grad:
                # the scaling in NumPy (the same products) into a tensor's memory, handed to the law as the
                # NumPy array it reads (no conversion there)
                buf = self._rate_buf
                if buf is None or buf[0].shape != G.shape:
                    t = torch.empty_like(G)
                    buf = self.__dict__["_rate_buf"] = (t, t.numpy())
                rate = buf[1]
                np.multiply(self.kappa / n, G.numpy(), out=rate)
            else:
                rate = (self.kappa / n) * G  # (N, m): mean of kappa Phi e^T P b_i
        # the law's block step (no Optimizer hook wrapper per block; it picks the kernel): the cases as ints
        # from its in-place NumPy kernel (a tensor only where a record asks for one, see stats), else a tensor
        case = self.law.step_rate(rate, n * self.dt)
        cases = case if isinstance(case, list) else case.tolist()
        counts = self._counts_view
        if counts is None or counts[0] is not self.law_cases:
            counts = self._counts_view = (self.law_cases, self.law_cases.numpy())
        counts = counts[1]  # (a CPU tensor: one NumPy increment per output)
        for j, c in enumerate(cases):
            counts[c, j] += 1
        self.__dict__["_last_case"] = case

    def _block_end(self, k: int) -> bool:
        return (k - self._k0 + 1) >= self.update_every or k + 1 >= self._steps

    def _weight_views(self) -> tuple | None:
        """(W (N, m) as a tensor view, its NumPy view or None off the CPU) of the policy's contiguous
        weight, cached while the Parameter keeps its storage and shape (``GFNN.copy_from`` copies into
        it); None for a non-contiguous weight."""
        p = self._modules["policy"]._parameters["weight"]
        c = self._w_views
        if c is None or c[0] is not p or c[1] != p.data_ptr() or c[2] != p.shape:
            if not p.is_contiguous():
                return None
            W = p.detach().view(-1, self.m)
            c = self._w_views = (p, p.data_ptr(), p.shape, W, W.numpy() if W.device.type == "cpu" else None)
        return c[3], c[4]

    def weight_norms(self) -> Tensor:
        """||w_i|| (m,) of the controller's W (a new tensor)."""
        views = self._weight_views()
        if views is not None and views[1] is not None:  # (the same memory and strides as the reshape below)
            w = views[1]
            rn = self.law.reset_norms(self._modules["policy"]._parameters["weight"], w)  # (the last reset's)
            if rn is not None:
                return torch.from_numpy(rn.copy())  # (the same bytes: the same sums, computed once)
            return torch.from_numpy(np.sqrt(fast_einsum("ns,ns->s", w, w)))
        W = self._modules["policy"]._parameters["weight"].detach()
        if W.device.type == "cpu":  # once per block: NumPy's small-array call is ~4x cheaper than torch's
            w = W.numpy().reshape(-1, self.m)  # (np.einsum's C routine without its wrapper: the same sums)
            return torch.from_numpy(np.sqrt(fast_einsum("ns,ns->s", w, w)))
        return W.flatten(0, 1).norm(dim=0)

    def stats(self) -> dict[str, Any]:
        net = self._modules["policy"]  # (direct access: Module.__getattr__ is slow once per block)
        st = self.law.state.get(net._parameters["weight"])
        bound = st["bound"] if st else torch.full((self.m,), float("nan"))
        case = self._last_case
        if case is None:
            case = torch.full((self.m,), -1, dtype=torch.long)
        elif not isinstance(case, Tensor):  # (the float path's cases as ints: the same values)
            case = torch.tensor(case, dtype=torch.long)
        self.__dict__["_last_case"] = None
        return {"rules": net._parameters["centers"].shape[0], "w_norm": self.weight_norms(),
                "bound": bound.clone(), "law_case": case}

    def block_values(self) -> tuple | None:
        """:meth:`stats` as Python values, for the float path's block record (no tensor per block): (rules,
        ||w_i|| (m floats), the radii (m floats), the law's cases (m ints, or None before the first step),
        the learner's case ("" without a learner)), the same values as ``stats()`` holds, with the same side
        effects (the last case and record are consumed); None where the weight is not a float64 CPU tensor
        (nothing consumed: the caller takes :meth:`stats`)."""
        net = self._modules["policy"]  # (direct access: Module.__getattr__ is slow once per block)
        w = net._parameters["weight"]
        views = self._weight_views()
        if views is None or views[1] is None or views[1].dtype != np.float64:
            return None
        bound = self.law.radii_floats(w)  # (the floats the law's reset kept, while its bound is unchanged)
        if bound is None:
            bound = [math.nan] * self.m
        case = self._last_case
        if isinstance(case, Tensor):
            case = case.tolist()
        self.__dict__["_last_case"] = None
        v = views[1]
        rn = self.law.reset_norms(w, v)  # (the norms of the law's last reset while W keeps its bytes)
        if rn is not None:
            norms = rn.tolist()  # (the same bytes: the same sums, computed once)
        else:
            norms = np.sqrt(fast_einsum("ns,ns->s", v, v)).tolist()
        return net._parameters["centers"].shape[0], norms, bound, case, ""

    def num_parameters(self) -> int:
        return self.policy.weight.numel()


class RBFController(AdaptiveNetworkController):
    """Baseline: a fixed grid of Gaussian rules with the same adaptive law (14)-(17).

    The rules sit on a regular grid over chosen inputs of z_bar (default the joint angles) and are
    flat (width ``1e6`` scaled units) along the others; their consequents are first order in all inputs
    (or constants with ``order=0``). W(0) = 0, so the radius of eq. (16) cannot be ||w_i(0)||: a fixed
    ``radius`` is used instead (Wang's projection with a user bound).

    Args:
        input_range: (mins, maxs) of the (n+1) m inputs; the network maps them onto [-1, 1].
        grid: points per gridded input; grid_inputs: their indices.
        width: Gaussian width on the grid in scaled units (default: the grid spacing).
        radius: bound on every ||w_i||.
    """

    name = "rbf_grid"

    def __init__(self, K: Tensor, input_range, *, grid: int = 5, grid_inputs=(0, 1),
                 width: float | None = None, order: int = 1, radius: float = 2000.0, pd: str = "inverse_gain",
                 G_hat: Tensor | None = None, kappa: float = 1000.0, Q: Tensor | None = None,
                 update_every: int = 10) -> None:
        super().__init__(K, pd=pd, G_hat=G_hat, kappa=kappa, Q=Q, margin=1.0, update_every=update_every,
                         adapt=True)
        r = (self.n + 1) * self.m
        if isinstance(grid, bool) or not isinstance(grid, int) or grid < 2:
            raise ValueError(f"grid must be an int >= 2, got {grid!r}")
        if radius <= 0:
            raise ValueError("radius must be > 0")
        dtype = K.dtype
        self.policy = GFNN(r, self.m, order=order, dtype=dtype, device=K.device)
        self.policy.set_input_range(*input_range)
        pts = torch.linspace(-1, 1, grid, dtype=dtype)
        mesh = torch.cartesian_prod(*[pts] * len(grid_inputs)).reshape(-1, len(grid_inputs))
        centers = torch.zeros(mesh.shape[0], r, dtype=dtype)
        widths = torch.full((mesh.shape[0], r), 1e6, dtype=dtype)
        w = float(2 / (grid - 1)) if width is None else float(width)
        for j, i in enumerate(grid_inputs):
            centers[:, i] = mesh[:, j]
            widths[:, i] = w
        self.policy.add_rules(centers, widths)
        self.law = AdaptiveLaw(self.policy, kappa=self.kappa, PB=self.PB, margin=1.0)
        self.law.reset_bounds()
        self.law.state[self.policy.weight]["bound"].fill_(float(radius))

    def needs_update(self, k: int) -> bool:
        return self._block_end(k)

    def update(self, k: int, state: Tensor, tau: Tensor, qdd: Tensor | None) -> None:
        if self._block_end(k):
            self._adapt_block(k)
