"""`afnc fit`: run the G-FNN learning algorithm (spec §2) over a data set, one pass, and report.

DATA is a CSV file (a header row of column names), an .npz file, or the name of a built-in reference
data set (``dsi``, ``dsi_plant``, ``jang``, ``mackey_glass_discrete``, ``mackey_glass``; their test parts
are used unless --test is given). Prints and writes rules, train and test RMSE (and APE), case counts and
time per sample; ``--logdir DIR`` writes a run ``DIR/fit/<timestamp>[_<tag>]/`` (config.json,
summary.json, TensorBoard events).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from pathlib import Path

import torch

from .. import jsonio
from ._common import read_json, removing_on_failure, run_dir


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="G-FNN learning over a data set (CSV, .npz or a built-in reference set)")
    p.add_argument("data", metavar="DATA", help="CSV or .npz file, or a built-in data set name")
    p.add_argument("--config", metavar="CONFIG.json",
                   help="GFNNConfig fields: a JSON file, or inline JSON '{...}' (default: defaults)")
    p.add_argument("--test", metavar="TEST", help="test data, same format as DATA")
    p.add_argument("--out", metavar="RESULT.json", help="write the result here")
    p.add_argument("--logdir", metavar="DIR",
                   help="write a run (config.json, summary.json, TensorBoard) under "
                        "DIR/fit/<timestamp>[_<tag>]/ (default: no run)")
    p.add_argument("--tag", default="", help="suffix of the run directory name (with --logdir)")
    p.add_argument("--inputs", default=None,
                   help="CSV: comma-separated input columns (names or 0-based indices; default all but the "
                        "targets); .npz: the inputs array's key (default 'x')")
    p.add_argument("--targets", default=None,
                   help="CSV: comma-separated target columns (default the last); .npz: key (default 't')")
    p.add_argument("--order", type=int, default=1, choices=(0, 1), help="consequent order (default 1)")
    p.add_argument("--normalize", action="store_true", help="normalised output (D-FNN style)")
    p.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    p.add_argument("--save", metavar="MODEL.pt", help="save network and learner state (torch.save)")
    p.add_argument("--refine", type=int, metavar="EPOCHS", default=None,
                   help="after the one pass, refine every parameter for up to EPOCHS epochs "
                        "(afnc_torch.refine: least squares for the consequents alternating with "
                        "gradient steps on centres and widths); settings from the config's 'refine' object; "
                        "needs --validation N (or the refine object's val_fraction) to choose the epoch")
    p.add_argument("--validation", type=int, metavar="N", default=0,
                   help="hold the last N training samples out of everything for validation (with --refine: "
                        "early stopping on them; default 0: none)")
    p.set_defaults(func=run)


def load_table(path: str, inputs: str | None, targets: str | None, dtype) -> tuple[torch.Tensor, ...]:
    """Inputs (n, r) and targets (n, s) from a CSV (with header) or .npz file
    (:func:`afnc_torch.offline.datasets.load_table`, which names the line and column of a bad cell)."""
    from ..offline.datasets import load_table as _load_table

    return _load_table(path, inputs, targets, dtype)[:2]


def _load(name: str, args, dtype, *, test: bool = False):
    """(x, t, x_test, t_test, input_names) of a data file or built-in set; (x, t) with ``test``."""
    from ..offline.datasets import DATASETS
    from ..offline.datasets import load_table as _load_table

    if not Path(name).exists() and name in DATASETS:
        ds = DATASETS[name](dtype=dtype)
        return (ds.x_test, ds.t_test) if test else (ds.x_train, ds.t_train, ds.x_test, ds.t_test, None)
    x, t, names, _ = _load_table(name, args.inputs, args.targets, dtype)
    return (x, t) if test else (x, t, None, None, names)


def _metrics(model, x, t) -> dict[str, float]:
    with torch.no_grad():
        y = model(x)
    out = {"rmse": float((y - t).square().mean().sqrt())}
    if bool((t != 0).all()):
        out["ape_percent"] = float(((t - y).abs() / t.abs()).mean() * 100)
    return out


def split_config(cfg_dict) -> tuple[dict, dict, dict]:
    """(GFNNConfig fields, network options, RefineConfig fields) of a --config object: either GFNNConfig
    fields alone, or {"gfnn": {...}, "network": {"order", "normalize"}, "refine": {...}} (plus an optional
    free-form "selection" note)."""
    if not isinstance(cfg_dict, dict):
        raise ValueError("--config must be a JSON object")
    if "gfnn" not in cfg_dict:
        return cfg_dict, {}, {}
    extra = set(cfg_dict) - {"gfnn", "network", "refine", "selection"}
    if extra:
        raise ValueError(f"unknown config keys {sorted(extra)} (expected gfnn, network, refine, selection)")
    network = dict(cfg_dict.get("network") or {})
    bad = set(network) - {"order", "normalize"}
    if bad:
        raise ValueError(f"unknown network options {sorted(bad)} (expected order, normalize)")
    return dict(cfg_dict["gfnn"]), network, dict(cfg_dict.get("refine") or {})


def run(args: argparse.Namespace) -> int:
    from .. import GFNN, GFNNConfig, GFNNLearner
    from ..learning import case_counts

    dtype = getattr(torch, args.dtype)
    cfg_dict = read_json(args.config) if args.config else {}
    gfnn_dict, network, refine_dict = split_config(cfg_dict)
    cfg = GFNNConfig.from_dict(gfnn_dict)
    refine_cfg = None
    if args.refine is not None:
        from ..offline.refinement import RefineConfig

        refine_cfg = RefineConfig(**{**refine_dict, "epochs": args.refine})
        if not args.validation and refine_cfg.val_fraction == 0:
            raise ValueError("--refine needs a validation split to choose its epoch: give --validation N "
                             "(the last N training samples), or \"val_fraction\" in the config's \"refine\" "
                             "object (the last fraction of the samples after the one pass)")
    x, t, x_te, t_te, names = _load(args.data, args, dtype)
    if args.test:
        x_te, t_te = _load(args.test, args, dtype, test=True)
    if x_te is not None and x_te.shape[1] != x.shape[1]:
        raise ValueError(f"test inputs have {x_te.shape[1]} columns, training inputs {x.shape[1]}")
    if args.validation < 0 or args.validation >= x.shape[0]:
        raise ValueError(f"--validation must be in 0..{x.shape[0] - 1}, got {args.validation}")
    x_val = t_val = None
    if args.validation:
        x, x_val = x[:-args.validation], x[-args.validation:]
        t, t_val = t[:-args.validation], t[-args.validation:]
    order = args.order if args.order != 1 else int(network.get("order", 1))
    normalize = bool(args.normalize or network.get("normalize", False))
    model = GFNN(x.shape[1], t.shape[1], order=order, normalize=normalize, dtype=dtype)
    learner = GFNNLearner(model, cfg)

    from tqdm import tqdm

    snaps = None
    if args.logdir:
        from ..viz import StructureSnapshots

        snaps = StructureSnapshots(step_scale=1.0)
        snaps.watch(model)

    def progress(i, n, rec):
        bar.update(1)
        if snaps is not None and rec.structure_changed:
            snaps.take(i)

    with tqdm(total=x.shape[0], desc="fit", unit="sample", disable=None, leave=False) as bar:
        t0 = time.perf_counter()
        history = learner.fit(x, t, progress=progress)
        elapsed = time.perf_counter() - t0
    refined = None
    if refine_cfg is not None:
        from ..offline.refinement import refine

        online = {f"train_{k}": v for k, v in _metrics(model, x, t).items()}
        if x_te is not None:
            online.update({f"test_{k}": v for k, v in _metrics(model, x_te, t_te).items()})
        with tqdm(total=refine_cfg.epochs, desc="refine", unit="epoch", disable=None, leave=False) as bar:
            res = refine(model, x, t, epochs=refine_cfg.epochs, config=refine_cfg,
                         validation=None if x_val is None else (x_val, t_val),
                         callback=lambda e, info: bar.update(1) if e else None)
        refined = {"config": dataclasses.asdict(refine_cfg), "online_one_pass": online, **res.to_dict()}
    summary = {
        "rules": model.num_rules,
        "samples": int(x.shape[0]),
        "ms_per_sample": 1e3 * elapsed / max(1, x.shape[0]),
        **{f"train_{k}": v for k, v in _metrics(model, x, t).items()},
        **({f"test_{k}": v for k, v in _metrics(model, x_te, t_te).items()} if x_te is not None else {}),
        "cases": case_counts(history),
        **({f"val_{k}": v for k, v in _metrics(model, x_val, t_val).items()} if x_val is not None else {}),
    }
    if refined is not None:
        summary["refined"] = True
    print(f"G-FNN: {summary['rules']} rules after {summary['samples']} samples "
          f"({summary['ms_per_sample']:.3f} ms per sample, {cfg.consequents}, lstsq={cfg.lstsq})")
    if refined is not None:
        split = (f"the last {args.validation} training samples" if args.validation else
                 f"the last {refine_cfg.val_fraction:g} of the training samples (val_fraction)")
        print(f"  refined: {refined['epochs']} of {refine_cfg.epochs} epochs, best epoch "
              f"{refined['best_epoch']} by the validation RMSE on {split}")
    for key in ("train_rmse", "train_ape_percent", "test_rmse", "test_ape_percent", "val_rmse"):
        if key in summary:
            print(f"  {key:18s} {summary[key]:.6g}")
    print("  cases A/B/C/D      " + "/".join(str(summary["cases"][c]) for c in "ABCD"))
    result = {
        "data": args.data,
        "test": args.test,
        "config": dataclasses.asdict(cfg),
        "summary": summary,
        "network": {"order": order, "normalize": normalize},
        "refine": refined,
        "rules_over_samples": [rec.num_rules for rec in history],
        "centers": model.centers.tolist(),
        "widths": model.widths.tolist(),
    }
    if args.out:
        jsonio.write_json(args.out, result)
        print(f"  result written to {args.out}")
    if args.save:
        torch.save({"model": model.state_dict(), "learner": learner.state_dict()}, args.save)
    if args.logdir:
        from ..viz import write_fit_run

        snaps.final(len(history))
        flat = {k: v for k, v in summary.items() if not isinstance(v, dict)}
        flat.update({f"case_{c}": n for c, n in summary["cases"].items()})
        config = {"gfnn": result["config"], "data": args.data, "test": args.test, "inputs": args.inputs,
                  "targets": args.targets, "order": args.order, "normalize": args.normalize,
                  "dtype": args.dtype}
        from ..viz import gfnn_applicable

        hparams = {**{f"gfnn.{k}": v for k, v in gfnn_applicable(config["gfnn"]).items()
                      if v is not None and not isinstance(v, (list, tuple, dict))},
                   "order": args.order, "normalize": args.normalize, "dtype": args.dtype}
        out = run_dir(args.logdir, "fit", args.tag)
        with removing_on_failure(out):
            jsonio.write_json(out / "config.json", config)
            jsonio.write_json(out / "summary.json", summary)
            write_fit_run(out, config, history, model, learner.input_min, learner.input_max, flat,
                          names=names, snapshots=snaps, hparams=hparams)
        print(f"  run written to {out}")
    return 0 if all(math.isfinite(v) for v in summary.values() if isinstance(v, float)) else 1
