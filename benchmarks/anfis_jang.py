"""ANFIS trained as Jang (1993) trained it, beside G-FNN + refinement, on Mackey-Glass (issue 24, section 3).

    python benchmarks/anfis_jang.py                 # both rows, one run; writes results/anfis_jang.json
    python benchmarks/anfis_jang.py --epochs 100    # fewer ANFIS epochs

ANFIS (J.-S. R. Jang, "ANFIS: adaptive-network-based fuzzy inference system", IEEE Trans. SMC 23(3),
1993, section V, example 3): 4 inputs, two generalised-bell membership functions per input
mu(x) = 1 / (1 + |(x - c) / a|^(2b)), initialised to cover each input's training range evenly (centres at
its ends, a = half the range, b = 2), the full grid of 2^4 = 16 rules, first-order (linear) consequents:
24 premise and 80 consequent parameters. Hybrid learning, each epoch: the forward pass solves the
consequents by least squares with the premises fixed; the backward pass takes one gradient step on the
premises (torch autograd) with the consequents fixed. Jang's step: Delta alpha = -kappa g / ||g|| with the
step size kappa (initial 0.01) times 1.1 after four successive decreases of the training error and times
0.9 after two successive up-down alternations (his heuristic rules 1 and 2; MATLAB's ``anfis`` defaults).

Protocol (the validation protocol of ``benchmarks/peers.py --validation``): the training part's first 400
samples train, its last 100 validate; every epoch is scored on the validation samples and the epoch with
the lowest validation RMSE is kept (the test part is touched only to score it). Jang's own protocol (all
500 training samples, 500 epochs, the last epoch) is reported beside it (``jang_protocol``).

The data are ``afnc_torch.offline.mackey_glass_delay()``: min-max scaled with training statistics, so an
RMSE here is the unscaled RMSE divided by the training target's range (about 0.88): Jang's checking RMSE
0.0015 on unscaled data is about 0.0017 here.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from afnc_torch import jsonio  # noqa: E402
from afnc_torch.offline.datasets import mackey_glass_delay  # noqa: E402

torch.set_num_threads(1)
F64 = torch.float64


class ANFIS(torch.nn.Module):
    """First-order Sugeno ANFIS with a full grid of generalised-bell MFs (Jang 1993, Fig. 2 / eq. 3).

    Args:
        lo, hi: (r,) the inputs' training ranges (the MFs' initial cover). n_mfs: MFs per input.
    Parameters: ``c``, ``a``, ``b`` (r, n_mfs): premise (bell centre, half width, slope);
    ``theta`` (n_rules, r + 1): consequents [p_1 .. p_r, q], solved by least squares, not by gradient.
    """

    def __init__(self, lo: torch.Tensor, hi: torch.Tensor, n_mfs: int = 2) -> None:
        super().__init__()
        lo, hi = lo.to(F64), hi.to(F64)
        r = lo.numel()
        frac = torch.linspace(0, 1, n_mfs, dtype=F64)
        self.c = torch.nn.Parameter(lo[:, None] + (hi - lo)[:, None] * frac[None, :])
        self.a = torch.nn.Parameter(((hi - lo) / (2 * (n_mfs - 1)))[:, None].expand(r, n_mfs).clone())
        self.b = torch.nn.Parameter(torch.full((r, n_mfs), 2.0, dtype=F64))
        grid = torch.tensor(list(itertools.product(range(n_mfs), repeat=r)))  # (n_rules, r)
        self.register_buffer("grid", grid)
        self.register_buffer("theta", torch.zeros(grid.shape[0], r + 1, dtype=F64))

    def normalized_firing(self, x: torch.Tensor) -> torch.Tensor:
        """(n, r) -> (n, n_rules): layer 3's normalised firing strengths."""
        z = (x[:, :, None] - self.c[None]) / self.a[None]  # (n, r, m)
        mu = 1.0 / (1.0 + (z.square() + 1e-300) ** self.b[None])  # |z|^(2b), differentiable at z = 0
        r = x.shape[1]
        w = mu[:, torch.arange(r), self.grid].prod(-1)  # (n, n_rules): mu[n, i, grid[j, i]] over i
        return w / w.sum(1, keepdim=True)

    def regressor(self, x: torch.Tensor) -> torch.Tensor:
        """(n, n_rules * (r + 1)): wbar_j * [x, 1], the linear least-squares problem of the consequents."""
        wbar = self.normalized_firing(x)
        xe = torch.cat([x, torch.ones_like(x[:, :1])], 1)
        return (wbar[:, :, None] * xe[:, None, :]).reshape(x.shape[0], -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.regressor(x) @ self.theta.reshape(-1, 1)

    def solve_consequents(self, x: torch.Tensor, t: torch.Tensor) -> None:
        """The forward pass's least squares (Jang's sequential LSE reaches the same minimum-norm solution)."""
        with torch.no_grad():
            A = self.regressor(x)
            sol = torch.linalg.lstsq(A, t, driver="gelsd").solution
            self.theta.copy_(sol.reshape(self.theta.shape))


def _rmse(y, t) -> float:
    return float((y - t).square().mean().sqrt())


def train_anfis(x, t, epochs=500, validation=None, kappa0=0.01, n_mfs=2, callback=None):
    """Hybrid learning (see the module docstring). Returns (model at the chosen epoch, info dict).

    With ``validation`` (x_val, t_val) the epoch of the lowest validation RMSE is kept; without, the last.
    Epoch e's model: the premises after e gradient steps, the consequents solved for them.
    """
    model = ANFIS(x.min(0).values, x.max(0).values, n_mfs)
    premises = [model.c, model.a, model.b]
    kappa, hist, errs, val_hist = kappa0, [], [], []
    since = 0  # the errors since the last step-size change: a change needs a fresh run of them
    best = (float("inf"), -1, None)
    for epoch in range(epochs + 1):
        model.solve_consequents(x, t)
        for p in premises:
            p.grad = None
        loss = (model(x) - t).square().sum() / 2
        loss.backward()
        err = float(loss.detach().mul(2).div(x.shape[0]).sqrt())
        errs.append(err)
        if validation is not None:
            with torch.no_grad():
                v = _rmse(model(validation[0]), validation[1])
            val_hist.append(v)
            if v < best[0]:
                best = (v, epoch, {k: s.detach().clone() for k, s in model.state_dict().items()})
        if callback is not None:
            callback(epoch, err)
        if epoch == epochs:
            break
        # Jang's step-size rules 1 and 2 on the training error sequence
        e = errs[since:]
        if len(e) >= 5 and all(e[-i] < e[-i - 1] for i in range(1, 5)):
            kappa *= 1.1
            hist.append(("up", epoch))
            since = len(errs) - 1
        elif len(e) >= 5 and e[-1] > e[-2] < e[-3] > e[-4] < e[-5]:
            kappa *= 0.9
            hist.append(("down", epoch))
            since = len(errs) - 1
        g = torch.cat([p.grad.reshape(-1) for p in premises])
        norm = float(g.norm())
        if norm > 0:
            with torch.no_grad():
                for p in premises:
                    p.sub_(kappa * p.grad / norm)
                model.a.clamp_(min=1e-6)  # a bell's width stays positive
    info = {"epochs": epochs, "train_rmse_last": errs[-1], "kappa_last": kappa,
            "step_size_changes": len(hist)}
    if validation is not None:
        model.load_state_dict(best[2])
        info.update(best_epoch=best[1], val_rmse=best[0], val_rmse_last=val_hist[-1])
    return model, info


def run_anfis_jang(ds, epochs=500, n_val=100):
    """The ANFIS row under the validation protocol and under Jang's own (both on ``ds``)."""
    x, t = ds.x_train[:-n_val], ds.t_train[:-n_val]
    xv, tv = ds.x_train[-n_val:], ds.t_train[-n_val:]
    a = time.perf_counter()
    model, info = train_anfis(x, t, epochs, validation=(xv, tv))
    dt = time.perf_counter() - a
    with torch.no_grad():
        row = {"rules": int(model.grid.shape[0]), "train_rmse": _rmse(model(x), t),
               "test_rmse": _rmse(model(ds.x_test), ds.t_test), "ms_per_sample": 1e3 * dt / len(x),
               "note": f"validated model (400 + 100), {epochs} epochs, best epoch {info['best_epoch']}",
               **info}
    a = time.perf_counter()
    jm, jinfo = train_anfis(ds.x_train, ds.t_train, epochs)
    dt = time.perf_counter() - a
    with torch.no_grad():
        jang = {"rules": int(jm.grid.shape[0]), "train_rmse": _rmse(jm(ds.x_train), ds.t_train),
                "test_rmse": _rmse(jm(ds.x_test), ds.t_test), "ms_per_sample": 1e3 * dt / len(ds.x_train),
                "note": f"Jang's protocol: all 500 training samples, last of {epochs} epochs", **jinfo}
    return row, jang


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--epochs", type=int, default=500, help="ANFIS epochs (default 500, Jang's)")
    ap.add_argument("--no-gfnn", action="store_true", help="only the ANFIS rows")
    args = ap.parse_args(argv)
    ds = mackey_glass_delay()
    out = {"torch": torch.__version__, "loadavg_start": os.getloadavg()}
    rows = {}
    validated, jang = run_anfis_jang(ds, args.epochs)
    rows["ANFIS as Jang (16 rules, hybrid, validated)"] = validated
    rows["ANFIS, Jang's protocol (500 train, last epoch)"] = jang
    if not args.no_gfnn:
        from peers import run_gfnn_refined

        rows["G-FNN + refine (offline)"], _ = run_gfnn_refined(ds)
    print(f"{'method':50s} {'rules':>5s} {'train RMSE':>10s} {'test RMSE':>10s} {'ms/sample':>10s}")
    for label, r in rows.items():
        print(f"{label:50s} {r['rules']:5d} {r['train_rmse']:10.5f} {r['test_rmse']:10.5f} "
              f"{r['ms_per_sample']:10.3f} {r.get('note', '')}")
    out.update(rows=rows, loadavg_end=os.getloadavg())
    path = Path(__file__).resolve().parent / "results" / "anfis_jang.json"
    path.parent.mkdir(exist_ok=True)
    jsonio.write_json(path, out)
    print(f"\nwritten {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
