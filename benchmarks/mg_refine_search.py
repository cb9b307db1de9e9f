"""Settings of the refined G-FNN on Mackey-Glass, chosen on a validation split (never on the test part).

    pip install optuna
    python benchmarks/mg_refine_search.py [--trials 300] [--timeout 2400] [--seed 0] [--no-test]

Protocol (issue 12): the training part (500 samples, ``datasets.mackey_glass_delay``) is split into its
first 400 samples (structure learning, least squares, gradient steps) and its last 100 (validation).
Optuna (TPE, seeded; the previous search's best trial enqueued first) searches the G-FNN settings (e_min,
k_err, k_mf, k_overlap, normalised output) and the refinement's (learning rate, ridge, optimiser Adam or
RMSprop, cosine decay ``lr_end``, ``premise_decay``), with a budget of 16 rules; each trial runs the G-FNN
algorithm on the 400, then :func:`afnc_torch.refine` (full batch, at most ``--max-epochs`` epochs, early
stopping after ``--patience`` epochs without a better validation RMSE) and scores the best validation
RMSE. The best trial's settings, with its epoch cap and patience, are written to
``benchmarks/configs/mackey_glass.json``. Only then is the test part touched (unless ``--no-test``): the
validated model itself (nothing retrained) is rebuilt by ``afnc fit mackey_glass --config
benchmarks/configs/mackey_glass.json --refine EPOCHS --validation 100`` (the same 400/100 split, the same
seeds; the run keeps its best validation epoch) and scored on the test part; the script prints that row
and writes ``benchmarks/results/mg_refine_search.json`` (every trial also goes to
``mg_refine_search_trials.json`` as it ends). ``--reuse`` skips the search and takes the best trial of
that file.

(A first version retrained on all 500 samples for the chosen epoch count; with minibatches of 400 that
meant batches of 400 and 100 there, unlike the validation runs, and the refinement diverged: test RMSE
0.0045. The validated model is what the settings were chosen for, so it is the one scored now.)
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from afnc_torch import GFNN, GFNNConfig, GFNNLearner  # noqa: E402
from afnc_torch.offline.datasets import mackey_glass_delay  # noqa: E402
from afnc_torch.offline.refinement import RefineConfig, refine  # noqa: E402

torch.set_num_threads(1)
F64 = torch.float64
N_VAL = 100
MAX_RULES = 16
FIXED = dict(e_max=0.5, input_range=([0.0] * 4, [1.0] * 4), max_rules=MAX_RULES)


# the previous search's best trial (60 trials over the first eight dimensions), tried first
PREVIOUS_BEST = dict(e_min=0.00104295215838677, k_err=5.0881442894587103e-05, k_mf=0.2873951182639704,
                     k_overlap=1.808314481772698, normalize=False, lr=0.046173501455957125,
                     ridge=1.3783399667456031e-08, optimizer="adam", lr_end=1.0, premise_decay=0.0)


def trial_settings(trial, max_epochs: int = 2000, patience: int = 300,
                   decay_range: tuple[float, float] | None = None) -> tuple[dict, dict, dict]:
    """(GFNNConfig fields, network options, RefineConfig fields) of a trial. ``decay_range``: search
    premise_decay log-uniformly in it instead of over {0, 1e-8, 1e-7, 1e-6}."""
    gfnn = dict(FIXED,
                e_min=trial.suggest_float("e_min", 1e-3, 6e-3, log=True),
                k_err=trial.suggest_float("k_err", 2e-5, 5e-4, log=True),
                k_mf=trial.suggest_float("k_mf", 0.1, 0.45),
                k_overlap=trial.suggest_float("k_overlap", 1.3, 3.0))
    network = {"normalize": trial.suggest_categorical("normalize", [False, True])}
    ref = dict(lr=trial.suggest_float("lr", 5e-3, 1e-1, log=True),
               ridge=trial.suggest_float("ridge", 1e-12, 1e-6, log=True),
               optimizer=trial.suggest_categorical("optimizer", ["adam", "rmsprop"]),
               lr_end=trial.suggest_categorical("lr_end", [1.0, 0.1, 0.01]),
               premise_decay=(trial.suggest_categorical("premise_decay", [0.0, 1e-8, 1e-7, 1e-6])
                              if decay_range is None else
                              trial.suggest_float("premise_decay", *decay_range, log=True)),
               batch_size=400, patience=patience, epochs=max_epochs)
    return gfnn, network, ref


def validate(gfnn: dict, network: dict, ref: dict) -> dict:
    """One trial: the G-FNN algorithm on the first 400 training samples, then ``refine`` with early
    stopping on the last 100; the best validation RMSE and its epoch."""
    ds = mackey_glass_delay()
    x, t = ds.x_train[:-N_VAL], ds.t_train[:-N_VAL]
    xv, tv = ds.x_train[-N_VAL:], ds.t_train[-N_VAL:]
    net = GFNN(4, 1, dtype=F64, **network)
    GFNNLearner(net, GFNNConfig(**gfnn)).fit(x, t)
    res = refine(net, x, t, epochs=ref["epochs"], validation=(xv, tv), config=RefineConfig(**ref))
    return {"rules": net.num_rules, "val_rmse": min(res.val_rmse), "best_epoch": res.best_epoch,
            "val_rmse_epoch0": res.val_rmse[0], "epochs_run": res.epochs}


def main() -> int:
    import optuna

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=150)
    ap.add_argument("--timeout", type=float, default=None, help="stop the search after this many seconds")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-epochs", type=int, default=2000)
    ap.add_argument("--patience", type=int, default=300)
    ap.add_argument("--decay-range", type=float, nargs=2, metavar=("LO", "HI"), default=None,
                    help="search premise_decay log-uniformly in [LO, HI] (default: over 0, 1e-8, 1e-7, 1e-6)")
    ap.add_argument("--start-from", metavar="TRIALS.json", default=None,
                    help="enqueue the best trial of an earlier search's trials file first (instead of "
                         "PREVIOUS_BEST)")
    ap.add_argument("--reuse", action="store_true", help="take the best trial of the last search's results")
    ap.add_argument("--no-test", action="store_true",
                    help="write the config and stop: do not score the chosen model on the test part")
    args = ap.parse_args()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    records = []
    results = ROOT / "benchmarks" / "results" / "mg_refine_search.json"
    results.parent.mkdir(parents=True, exist_ok=True)
    trials_path = results.with_name("mg_refine_search_trials.json")

    def objective(trial):
        gfnn, network, ref = trial_settings(trial, args.max_epochs, args.patience, args.decay_range)
        out = validate(gfnn, network, ref)
        trial.set_user_attr("best_epoch", out["best_epoch"])
        trial.set_user_attr("rules", out["rules"])
        records.append({"number": trial.number, **trial.params, **out})
        trials_path.write_text(json.dumps(records, indent=1, allow_nan=False) + "\n")
        print(f"trial {trial.number:3d}: {out['rules']:2d} rules, val RMSE {out['val_rmse']:.5f} "
              f"(epoch {out['best_epoch']}) {trial.params}", flush=True)
        return out["val_rmse"]

    t0 = time.perf_counter()
    if args.reuse:
        old = json.loads(results.read_text())
        records = old["trials"]
        top = min(records, key=lambda r: r["val_rmse"])
        params = {k: top[k] for k in PREVIOUS_BEST}
        best_value, best_epoch, best_rules = top["val_rmse"], top["best_epoch"], top["rules"]
        search = old["config"]["selection"]["search"]
    else:
        study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=args.seed))
        first = PREVIOUS_BEST
        if args.start_from:
            earlier = json.loads(Path(args.start_from).read_text())
            first = {k: min(earlier, key=lambda r: r["val_rmse"])[k] for k in PREVIOUS_BEST}
        study.enqueue_trial(first)
        study.optimize(objective, n_trials=args.trials, timeout=args.timeout)
        best = study.best_trial
        params, best_value = best.params, best.value
        best_epoch, best_rules = best.user_attrs["best_epoch"], best.user_attrs["rules"]
        search = (f"optuna TPE, seed {args.seed}, {len(study.trials)} trials, the first the best of "
                  f"{args.start_from or 'the previous search'}"
                  + (f", premise_decay in {args.decay_range}" if args.decay_range else "")
                  + " (benchmarks/mg_refine_search.py)")
    # the trial's own settings (its epoch cap and patience): with --validation 100 the run keeps the
    # best validation epoch, so the command rebuilds the validated model itself
    gfnn, network, ref = trial_settings(optuna.trial.FixedTrial(params), args.max_epochs, args.patience,
                                        args.decay_range)
    config = {
        "gfnn": gfnn, "network": network, "refine": ref,
        "selection": {
            "protocol": f"structure, least squares and gradient steps on the first {500 - N_VAL} training "
                        f"samples; validation RMSE on the last {N_VAL}; test part unused",
            "search": search,
            "val_rmse": best_value, "rules": best_rules,
            "best_epoch": best_epoch,
            "epochs": "the trial's epoch cap and patience; with --validation 100 the run keeps the best "
                      "validation epoch (best_epoch): the validated model itself",
            "command": f"afnc fit mackey_glass --config benchmarks/configs/mackey_glass.json --refine "
                       f"{ref['epochs']} --validation {N_VAL} --out R.json",
        },
    }
    cfg_path = ROOT / "benchmarks" / "configs" / "mackey_glass.json"
    cfg_path.parent.mkdir(parents=True, exist_ok=True)
    cfg_path.write_text(json.dumps(config, indent=2, allow_nan=False) + "\n")
    if args.no_test:
        results.write_text(json.dumps({"config": config, "search_seconds": time.perf_counter() - t0,
                                       "trials": records}, indent=2, allow_nan=False) + "\n")
        print(f"chosen on validation: val RMSE {best_value:.5f}, {best_rules} rules; {cfg_path} written "
              "(test part not scored)")
        return 0
    # the test part, once: the chosen settings through the CLI, on the whole training part
    from afnc_torch.cli import main as afnc

    out = ROOT / "benchmarks" / "results" / "mg_refined_fit.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    afnc(["fit", "mackey_glass", "--config", str(cfg_path), "--refine", str(ref["epochs"]),
          "--validation", str(N_VAL), "--out", str(out)])
    fit = json.loads(out.read_text())
    result = {"config": config, "search_seconds": time.perf_counter() - t0, "trials": records,
              "test": fit["summary"]}
    results.write_text(json.dumps(result, indent=2, allow_nan=False) + "\n")
    print(f"chosen on validation: val RMSE {best_value:.5f}; the validated model: "
          f"{fit['summary']['rules']} rules, test RMSE {fit['summary']['test_rmse']:.5f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
