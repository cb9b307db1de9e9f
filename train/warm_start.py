"""Cold start vs warm start of ``afnc reproduce`` (docs/offline.md's warm-start table).

Runs the paper's task (the default ReproduceConfig, or ``--config``) four ways and prints the per-trial
RMSE of both joints side by side:

* ``cold``: the AFNC as ``afnc reproduce`` runs it (no rules at t = 0);
* ``warm``: ``afnc reproduce --init MODEL``: the trained model as W(0) and its rules, learning and
  adaptation on, with the warm-start settings ``experiment.WARM_START`` that ``--init`` adds;
* ``warm_cold_learner``: as ``warm`` without those settings (the learner of a cold start on the loaded
  network; only with ``--variants``);
* ``warm_frozen``: warm, structure learning off, adaptive law on (the controller ``afnc evaluate``
  runs on every plant);
* ``warm_alone``: warm, learning and adaptation off (the trained model alone, plus the PD-like term).

With ``--transient`` it measures instead what shapes trial 1 (the start-up transient: the arm at rest,
the ellipse already moving), over the first 2 s: the PD-like term alone, the exact inverse dynamics and
the trained model as feed-forward at the desired state (eq. 11's reading, the AFNC's), at the actual
state with the desired acceleration, and as computed torque (eq. 7, ``afnc.pd=model``).

It also reports the first trial from which each run meets 0.05 rad on both joints in every later trial,
and writes everything as JSON (``--out``).

    python train/warm_start.py --init models/two_link_inverse --out runs/warm_start.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

VARIANTS = {
    "cold": (None, []),
    "warm": ("init", []),
    "warm_cold_learner": ("raw", []),
    "warm_frozen": ("init", ["afnc.learn=false"]),
    "warm_alone": ("init", ["afnc.learn=false", "afnc.adapt=false"]),
}


def first_trial_meeting(rmse, threshold: float) -> int | None:
    """1-based first trial from which every later trial has RMSE <= threshold on both joints."""
    n = len(rmse)
    for i in range(n):
        if all(max(row) <= threshold for row in rmse[i:]):
            return i + 1
    return None


def transient(model, base) -> dict:
    """Trial-1 and trial-2 RMSE (q1, q2) of the feed-forward forms of the start-up transient check."""
    import torch

    from afnc_torch.control import Controller
    from afnc_torch.sim.experiment import apply_override, build
    from afnc_torch.sim.simulate import simulate

    cfg = apply_override(base, "duration=2.0")
    plant, traj, pd = build(cfg, "pd")
    dist = plant.disturbance

    class AtActualState(Controller):
        """tau = f(q, q', q_d'') + G_hat^-1 K e: a model evaluated at the actual state, the desired q''."""

        name = "at_actual_state"

        def __init__(self, f):
            super().__init__(pd.K, pd="inverse_gain", G_hat=pd.G_hat)
            self.f = f

        def act(self, k, state):
            x = torch.cat([state, self._zd[k:k + 1, 2 * self.m:]], -1)
            return self.f(x, self._times[k:k + 1]) + self.error(k, state) @ self.pd_gain_T

    def exact(x, t):
        return plant.inverse_dynamics(x[:, :2], x[:, 2:4], x[:, 4:], dist(t))

    def trained(x, t):
        return model(x).detach()

    x0 = torch.tensor([cfg.plant.initial_state], dtype=torch.float64)
    rows = {}

    def record(name, rec):
        rows[name] = rec.trial_rmse[:2, 0].tolist()

    alone = ["afnc.learn=false", "afnc.adapt=false"]
    for name, ctrl_name, sets, m in (
        ("cold AFNC (afnc reproduce)", None, [], None),
        ("PD-like term alone", "pd", [], None),
        ("exact model at z_d (eq. 11)", "pd_exact_ff", [], None),
        ("trained model at z_d (eq. 11, warm_alone)", None, alone, model),
        ("exact model, computed torque (eq. 7)", "pd_exact_ff", ["afnc.pd=model"], None),
        ("trained model, computed torque (eq. 7)", None, alone + ["afnc.pd=model"], model),
    ):
        c = cfg
        for s in sets:
            c = apply_override(c, s)
        rec, _ = run_variant(c, ctrl_name, m)
        record(name, rec)
    for name, f in (("exact model at (q, q', q_d'')", exact), ("trained model at (q, q', q_d'')", trained)):
        record(name, simulate(plant, AtActualState(f), traj, cfg.duration, cfg.dt, initial_state=x0,
                              trial_length=cfg.trial_length))
    return rows


def run_variant(cfg, controller, model):
    from afnc_torch.sim.experiment import run

    return run(cfg, controller, model=model)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--init", default="models/two_link_inverse",
                   help="exported model stem, or a resume file (.pt: the learner's state too)")
    p.add_argument("--config", default=None, help="a reproduce config.json")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="reproduce overrides")
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--threshold", type=float, default=0.05)
    p.add_argument("--variants", default="cold,warm,warm_frozen,warm_alone",
                   help="comma-separated subset of " + ",".join(VARIANTS))
    p.add_argument("--out", default=None, help="JSON file for the results")
    p.add_argument("--transient", action="store_true", help="the start-up transient check (trial 1) instead")
    args = p.parse_args(argv)


    from afnc_torch.cli.reproduce import load_init
    from afnc_torch.sim.experiment import WARM_START, ReproduceConfig, apply_override, run

    if args.config:
        base = ReproduceConfig.from_dict(json.loads(Path(args.config).read_text()))
    else:
        base = ReproduceConfig()
    if args.duration is not None:
        base = apply_override(base, f"duration={args.duration}")
    for s in args.set:
        base = apply_override(base, s)
    model, learner_state = load_init(args.init)
    if args.transient:
        rows = transient(model, base)
        print("start-up transient: RMSE (rad) q1 / q2 in trials 1 and 2")
        for name, r in rows.items():
            print(f"{name:45s} {r[0][0]:.3f} / {r[0][1]:.3f}   {r[1][0]:.3f} / {r[1][1]:.3f}")
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            from afnc_torch import jsonio
            jsonio.write_json(args.out, {"init": args.init, "transient": rows})
        return 0
    results = {}
    for name in args.variants.split(","):
        init, sets = VARIANTS[name]
        cfg = base
        # as afnc reproduce --init: the warm-start settings first, the user's --set over them
        for s in (list(WARM_START) + args.set if init == "init" else []) + sets:
            cfg = apply_override(cfg, s)
        t0 = time.perf_counter()
        rec, ctrl = run(cfg, model=model if init else None, learner_state=learner_state if init else None)
        rmse = rec.trial_rmse[:, 0].tolist()  # (trials, 2)
        results[name] = {
            "trial_rmse": rmse,
            "first_trial_meeting": first_trial_meeting(rmse, args.threshold),
            "final_rules": int(rec.rules[-1]) if rec.rules.numel() else 0,
            "min_rules": int(rec.rules.min()) if rec.rules.numel() else 0,
            "max_rules": int(rec.rules.max()) if rec.rules.numel() else 0,
            "max_norm_over_bound": rec.max_norm_ratio() if rec.w_norm.numel() else None,
            "wall_s": time.perf_counter() - t0,
        }
        print(f"{name}: done in {results[name]['wall_s']:.1f} s", file=sys.stderr)
    names = list(results)
    trials = len(next(iter(results.values()))["trial_rmse"])
    print("per-trial RMSE (rad), q1 / q2")
    print(f"{'trial':>5} " + " ".join(f"{n:>17}" for n in names))
    for i in range(trials):
        cells = ["{:.4f} / {:.4f}".format(*results[n]["trial_rmse"][i]) for n in names]
        print(f"{i + 1:>5} " + " ".join(f"{c:>17}" for c in cells))
    print(f"{'meets':>5} " + " ".join(f"{str(results[n]['first_trial_meeting']):>17}" for n in names)
          + f"   (first trial from which both joints stay <= {args.threshold} rad)")
    print(f"{'rules':>5} " + " ".join(f"{results[n]['final_rules']:>17}" for n in names))
    if "cold" in results and "warm" in results:
        c, w = results["cold"], results["warm"]
        lower = all(max(wr) < max(cr) for wr, cr in zip(w["trial_rmse"], c["trial_rmse"]))
        lower_each = all(wr[j] < cr[j] for wr, cr in zip(w["trial_rmse"], c["trial_rmse"]) for j in range(2))
        fw, fc = w["first_trial_meeting"], c["first_trial_meeting"]
        earlier = fw is not None and (fc is None or fw < fc)
        print(f"warm meets {args.threshold} rad at least one trial earlier than cold: {earlier}; "
              f"lower RMSE in every trial (both joints): {lower_each} (worse joint: {lower})")
        results["targets"] = {"earlier": earlier, "lower_every_trial_both_joints": lower_each,
                              "lower_every_trial_worse_joint": lower}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        from afnc_torch import jsonio
        jsonio.write_json(args.out, {"init": args.init, "results": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
