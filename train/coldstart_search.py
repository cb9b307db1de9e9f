"""Cold-start search of ``afnc reproduce``'s free settings (how the default was chosen; docs/reproduce.md).

Runs variants sequentially in one process (one torch thread), each a list of --set overrides on the
default ReproduceConfig, optionally also under the four perturbations (plant.me=1.9/2.1,
disturbance.scale=0.95/1.05). One JSON line per run in --out.

    python train/coldstart_search.py --variant "afnc.kappa=5" --grid afnc.gfnn.e_min=3,5 \
        --out runs/sweeps/coldstart_x.jsonl
    python train/coldstart_search.py --variant "..." --perturb
    python train/coldstart_search.py --diag "afnc.gfnn.beta=0.99"   # model error on the path over time
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

torch.set_num_threads(1)

from afnc_torch import jsonio  # noqa: E402
from afnc_torch.experiment import ReproduceConfig, apply_override, run  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from sensitivity import grid_variants  # noqa: E402

PERTURB = [["plant.me=1.9"], ["plant.me=2.1"], ["disturbance.scale=0.95"], ["disturbance.scale=1.05"]]


def overshoot(rec) -> float:
    step = float(rec.times[1] - rec.times[0]) if rec.steps > 1 else 1.0
    per = max(1, int(round(rec.trial_length / step)))
    e2 = rec.error[:per, 0, 1]
    sign = 1.0 if float(e2[0]) >= 0 else -1.0
    return float((-sign * e2).clamp_min(0).max()) if e2.numel() else 0.0


def one(overrides, tag=""):
    try:
        cfg = ReproduceConfig()
        for s in overrides:
            cfg = apply_override(cfg, s)
    except (ValueError, TypeError) as exc:
        return {"overrides": overrides, "error": f"{type(exc).__name__}: {exc}"}
    torch.manual_seed(0)
    t0 = time.perf_counter()
    try:
        rec, ctrl = run(cfg)
    except Exception as exc:  # noqa: BLE001
        return {"overrides": overrides, "error": f"{type(exc).__name__}: {exc}"}
    rmse = rec.trial_rmse[:, 0]
    every = max(1, int(round(1.0 / (cfg.dt * getattr(ctrl, "update_every", 10)))))
    r1 = [round(v, 5) for v in rmse[:, 0].tolist()]
    r2 = [round(v, 5) for v in rmse[:, 1].tolist()]
    mx = [max(a, b) for a, b in zip(r1, r2)]
    first_ok = next((i + 1 for i in range(len(mx)) if all(v <= 0.05 for v in mx[i:])), None)
    return {
        "tag": tag,
        "overrides": overrides,
        "rmse_q1": r1,
        "rmse_q2": r2,
        "first_trial_all_le_0.05": first_ok,
        "t10_max": mx[-1] if mx else None,
        "rules_per_s": rec.rules[every - 1::every].tolist() if rec.rules.numel() else [],
        "max_rules": int(rec.rules.max()) if rec.rules.numel() else 0,
        "final_rules": int(rec.rules[-1]) if rec.rules.numel() else 0,
        "overshoot_q2_t1": round(overshoot(rec), 4),
        "max_norm_over_bound": rec.max_norm_ratio() if rec.w_norm.numel() else None,
        "diverged_at": rec.diverged_at,
        "wall_s": round(time.perf_counter() - t0, 2),
        "learner_cases": rec.info.get("learner_cases"),
        "syncs": rec.info.get("syncs"),
    }


def fmt(row):
    if "error" in row:
        return f"{' '.join(row['overrides'])}: {row['error']}"
    r1, r2 = row["rmse_q1"], row["rmse_q2"]
    cells = " ".join(f"{a:.3f}/{b:.3f}" for a, b in zip(r1, r2))
    sets = " ".join(row["overrides"]) or "(default)"
    return (f"[{row['tag']}] {sets}\n   {cells} | ok@{row['first_trial_all_le_0.05']}"
            f" t10max {row['t10_max']:.4f} | rules {row['rules_per_s']} | os {row['overshoot_q2_t1']:.3f}"
            f" | {row['wall_s']} s")


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--variant", action="append", default=[])
    p.add_argument("--grid", action="append", default=[])
    p.add_argument("--base", action="append", default=[])
    p.add_argument("--perturb", action="store_true", help="also run the four perturbations of each variant")
    p.add_argument("--perturb-only", action="store_true")
    p.add_argument("--out", default=None)
    p.add_argument("--diag", default=None, help="overrides of one run: print the model error over time")
    p.add_argument("--random", type=int, default=0, help="random search: this many nominal candidates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--space", default="1")
    p.add_argument("--screen", default="4,0.02", help="first_ok<=A and t10max<=B -> run the perturbations")
    a = p.parse_args(argv)
    if a.random:
        return random_search(a)
    if a.diag is not None:
        diag(a.diag.split())
        return 0
    variants = [v.split() for v in a.variant]
    variants += grid_variants(a.grid)
    if not variants:
        variants = [[]]
    base = [s for b in a.base for s in b.split()]
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("a") as f:
        for v in variants:
            v = base + v
            runs = [] if a.perturb_only else [("nominal", v)]
            if a.perturb or a.perturb_only:
                runs += [(pp[0], v + pp) for pp in PERTURB]
            for tag, ov in runs:
                row = one(ov, tag)
                f.write(jsonio.dumps(row, indent=None))
                f.flush()
                print(fmt(row), flush=True)
    return 0




def diag(overrides, every_s=0.1):
    """Model error on the desired path over time: learner net and controller W vs the exact inverse
    dynamics (N m RMS per joint over one period), plus the position error, every ``every_s``."""
    from afnc_torch.simulate import simulate

    cfg = ReproduceConfig()
    for s in overrides:
        cfg = apply_override(cfg, s)
    torch.manual_seed(0)
    from afnc_torch.experiment import build
    plant, traj, ctrl = build(cfg)
    t = torch.arange(200, dtype=torch.float64) / 200
    q, qd, qdd = traj(t)
    X = torch.cat([q, qd, qdd], -1)
    T = plant.inverse_dynamics(q, qd, qdd, plant.disturbance(t))
    rows = []

    def cb(k, n):
        with torch.no_grad():
            out = {"t": round(k * cfg.dt, 3), "rules": ctrl.model.num_rules}
            for name, net in (("model", ctrl.model), ("policy", ctrl.policy)):
                if net.num_rules:
                    y = net(X)
                    out[name] = [round(v, 1) for v in (y - T).square().mean(0).sqrt().tolist()]
                else:
                    out[name] = [round(v, 1) for v in T.square().mean(0).sqrt().tolist()]
            out["cases"] = dict(ctrl.learner_cases)
            rows.append(out)

    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    rec = simulate(plant, ctrl, traj, cfg.duration, cfg.dt, initial_state=x0, trial_length=cfg.trial_length,
                   callback=cb, callback_every=int(round(every_s / cfg.dt)))
    err = rec.error[:, 0, :2]
    step = int(round(every_s / cfg.dt))
    prev = None
    for i, r in enumerate(rows):
        seg = err[i * step:(i + 1) * step]
        rms = seg.square().mean(0).sqrt().tolist()
        c = r["cases"]
        dc = {k: c[k] - (prev or {}).get(k, 0) for k in c}
        prev = c
        print(f"t {r['t']:5.2f} |e| {rms[0]:.3f}/{rms[1]:.3f} rules {r['rules']:2d} model {r['model']} "
              f"policy {r['policy']} cases {''.join(k * v for k, v in dc.items() if k != 'first')}")
    return rows


SPACE = {
    "afnc.gfnn.beta": ("u", 0.94, 0.96),
    "afnc.kappa": ("log", 10, 60),
    "afnc.gfnn.e_min": ("u", 1.5, 4.0),
    "afnc.gfnn.k_err": ("log", 0.003, 0.02),
    "afnc.gfnn.forgetting": ("c", 0.98, 0.99, 0.995),
    "afnc.gfnn.window": ("c", 200, 300, 400),
    "afnc.learn_gate": ("c", "inf", 1.0, 0.8),
    "afnc.gfnn.e_max": ("u", 70, 130),
    "afnc.gfnn.k_overlap": ("c", 1.7, 2.0, 2.5),
    "input_range_factor": ("c", 1.2, 1.3, 1.4),
}


def sample(rng, space):
    import math as _m
    out = []
    for k, spec in space.items():
        kind = spec[0]
        if kind == "u":
            v = round(rng.uniform(spec[1], spec[2]), 4)
        elif kind == "log":
            v = round(_m.exp(rng.uniform(_m.log(spec[1]), _m.log(spec[2]))), 4)
        else:
            v = rng.choice(spec[1:])
        out.append(f"{k}={v}")
    return out


SPACE2 = dict(SPACE)
SPACE2.update({
    "afnc.gfnn.k_err": ("log", 0.001, 0.006),
    "afnc.gfnn.forgetting": ("c", 0.995, 0.999, 1.0),
    "afnc.gfnn.max_rules": ("c", 9, 12),
})
SPACES = {"1": SPACE, "2": SPACE2}


def random_search(a):
    import random
    space = SPACES[a.space]
    rng = random.Random(a.seed)
    lim_ok, lim_t10 = a.screen.split(",")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    base = [s for b in a.base for s in b.split()]
    with out.open("a") as f:
        for _ in range(a.random):
            v = base + sample(rng, space)
            row = one(v, "nominal")
            f.write(jsonio.dumps(row, indent=None))
            f.flush()
            print(fmt(row), flush=True)
            if "error" in row or row["first_trial_all_le_0.05"] is None:
                continue
            if row["first_trial_all_le_0.05"] <= int(lim_ok) and row["t10_max"] <= float(lim_t10):
                for pp in PERTURB:
                    r2 = one(v + pp, pp[0])
                    f.write(jsonio.dumps(r2, indent=None))
                    f.flush()
                    print(fmt(r2), flush=True)
                    if "error" in r2 or r2["t10_max"] > 0.2:
                        break  # one failed perturbation is enough to reject
    return 0


if __name__ == "__main__":
    sys.exit(main())
