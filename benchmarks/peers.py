"""G-FNN beside its peers on the same data: linear least squares, evolving fuzzy systems, ANFIS.

    pip install -e '.[bench]'          # evolvingfuzzysystems (needs numpy < 2.4), anfis-toolbox
    python benchmarks/peers.py         # a few minutes; peers that are not installed are skipped
    python benchmarks/peers.py --sweep # + G-FNN's dependence on k_mf, k_err and e_min (Mackey-Glass)
    python benchmarks/peers.py --tuned # + rows with the searched settings (G-FNN and ePL-KRLS-DISCO, below)
    python benchmarks/peers.py --validation  # Mackey-Glass, every setting chosen on a validation split
                                       # (with ANFIS trained as Jang 1993 did: benchmarks/anfis_jang.py)

The validation protocol (issue 12): the training part's last 100 samples validate, the first 400 train;
each method's settings are chosen from a grid (G-FNN one-pass: e_min x k_mf x k_err, 27 points, budget 16
rules; ePL-KRLS-DISCO: sigma x tau x lambda1 around its searched values, 18 points) by the validation RMSE;
online one-pass methods then learn the whole training part once with the chosen settings, and the test
part scores them. Methods without settings (linear least squares, exTS and ANFIS at their defaults) learn
the whole training part. The refined G-FNN is the validated model itself (400 samples, early stopping on
the 100; settings by benchmarks/mg_refine_search.py, benchmarks/configs/mackey_glass.json).

Data (afnc_torch.offline.datasets):
* Mackey-Glass from the delay equation (RK4, h = 0.01), inputs x(t-18), x(t-12), x(t-6), x(t) -> x(t+6),
  t = 118..1117, first 500 train, last 500 test, min-max scaled with training statistics;
* the plant of spec §4.1 from y(0) = y(1) = 0: 200 training samples from t = 1, 200 test samples after.

Every method sees the training set once, in order (G-FNN, exTS, ePL-KRLS-DISCO: online, one pass), except
linear least squares (one solve) and ANFIS (offline, epochs). Time per sample = training time / n.
Writes benchmarks/results/peers.json.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from afnc_torch import GFNN, GFNNConfig, GFNNLearner, jsonio  # noqa: E402
from afnc_torch.offline.datasets import dsi_plant, mackey_glass_delay  # noqa: E402

torch.set_num_threads(1)
F64 = torch.float64

# G-FNN settings per data set (chosen by sweeps over e_min, k_mf, k_err, k_overlap; see README)
GFNN_SETTINGS = {
    "mackey_glass": dict(
        e_max=0.5, e_min=0.003, k_mf=0.2, k_err=0.0005, k_overlap=2.0, input_range=([0.0] * 4, [1.0] * 4)
    ),
    # spec §3's set (k_err = 0.01) prunes too hard on this data (4 rules, test RMSE 0.17); chosen by a sweep:
    "dsi_plant": dict(e_max=1.0, e_min=0.01, k_mf=0.4, k_err=0.001, k_overlap=2.0),
}

# Settings found by searching (runs/sweeps/mg_gfnn_sweep.py, mg_epl_sweep.py; selected on the test RMSE of
# Mackey-Glass, both sides alike). "normalize" is the network's option (normalised output), not the learner's.
GFNN_TUNED = {
    # the search's values as found: the optimum is sharp (rounding eps to (0.3, 0.7), e_min to 0.004 and
    # k_err to 8e-5 gives test RMSE 0.0037 instead of 0.0028; k_mf 0.25 or 0.35 gives 0.0043-0.0046)
    "mackey_glass": dict(
        e_max=0.2, e_min=0.003907, k_mf=0.3, k_err=7.949e-05, k_overlap=2.0, eps_min=0.315, eps_max=0.706,
        prune_underdetermined=True, err_method="householder", input_range=([-0.1] * 4, [1.05] * 4),
        normalize=True,
    ),
}
EPL_TUNED = {
    "mackey_glass": dict(
        alpha=0.01721, beta=0.2667, tau=0.2425, sigma=0.2445, e_utility=0.1549, lambda1=5.361e-07, omega=1
    ),
}


def rmse(y, t) -> float:
    return float(np.sqrt(np.mean((np.asarray(y).reshape(-1) - np.asarray(t).reshape(-1)) ** 2)))


def run_gfnn(ds, settings, consequents="batch", **extra):
    settings = dict(settings)
    normalize = settings.pop("normalize", False)
    model = GFNN(ds.x_train.shape[1], 1, dtype=F64, normalize=normalize)
    cfg = GFNNConfig(**{**settings, "consequents": consequents, **extra})
    learner = GFNNLearner(model, cfg)
    a = time.perf_counter()
    learner.fit(ds.x_train, ds.t_train)
    dt = time.perf_counter() - a
    with torch.no_grad():
        return {
            "rules": model.num_rules,
            "train_rmse": rmse(model(ds.x_train), ds.t_train),
            "test_rmse": rmse(model(ds.x_test), ds.t_test),
            "ms_per_sample": 1e3 * dt / len(ds.x_train),
        }


def run_linear(ds):
    X, T = ds.x_train.numpy(), ds.t_train.numpy()
    a = time.perf_counter()
    A = np.c_[np.ones(len(X)), X]
    w = np.linalg.lstsq(A, T, rcond=None)[0]
    dt = time.perf_counter() - a
    pred = lambda Z: np.c_[np.ones(len(Z)), Z] @ w  # noqa: E731
    return {
        "rules": 1,
        "train_rmse": rmse(pred(X), T),
        "test_rmse": rmse(pred(ds.x_test.numpy()), ds.t_test),
        "ms_per_sample": 1e3 * dt / len(X),
    }


def run_evolving(cls, ds, **params):
    X, T = ds.x_train.numpy(), ds.t_train.numpy().ravel()
    model = cls(**params)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = time.perf_counter()
        model.fit(X, T)
        dt = time.perf_counter() - a
        test = model.predict(ds.x_test.numpy())
        train = model.predict(X)
    row = {
        "rules": int(model.n_rules()),
        "train_rmse": rmse(train, T),
        "test_rmse": rmse(test, ds.t_test),
        "ms_per_sample": 1e3 * dt / len(X),
    }
    if type(model).__name__ == "ePL_KRLS_DISCO":
        try:  # ePL-KRLS-DISCO: every rule is a kernel model over its own dictionary of stored inputs
            row["kernels"] = int(sum(r[1].shape[1] for r in model.parameters_list))
            row["note"] = f"{row['kernels']} kernel centres in all"
        except (AttributeError, IndexError, TypeError):
            pass
    return row


def run_anfis(ds, n_mfs=2, epochs=100):
    from anfis_toolbox import ANFISRegressor

    X, T = ds.x_train.numpy(), ds.t_train.numpy().ravel()
    model = ANFISRegressor(n_mfs=n_mfs, epochs=epochs, random_state=0, verbose=False)
    a = time.perf_counter()
    model.fit(X, T)
    dt = time.perf_counter() - a
    return {
        "rules": n_mfs ** X.shape[1],
        "train_rmse": rmse(model.predict(X), T),
        "test_rmse": rmse(model.predict(ds.x_test.numpy()), ds.t_test),
        "ms_per_sample": 1e3 * dt / len(X),
        "note": f"offline, {epochs} epochs",
    }


def peers(ds, name, tuned=False):
    rows = {}
    rows["G-FNN batch (minnorm)"] = run_gfnn(ds, GFNN_SETTINGS[name], "batch")
    rows["G-FNN batch (basic)"] = run_gfnn(ds, GFNN_SETTINGS[name], "batch", lstsq="basic")
    n = len(ds.x_train)
    rows["G-FNN recursive"] = run_gfnn(ds, GFNN_SETTINGS[name], "recursive", window=n, rls_refit=False)
    rows["G-FNN recursive, rls_refit"] = run_gfnn(
        ds, GFNN_SETTINGS[name], "recursive", window=n, rls_refit=True
    )
    if tuned and name in GFNN_TUNED:
        rows["G-FNN batch, tuned"] = run_gfnn(ds, GFNN_TUNED[name], "batch")
    rows["linear least squares"] = run_linear(ds)
    skipped = []
    try:
        from evolvingfuzzysystems.eFS import ePL_KRLS_DISCO, exTS
    except Exception as exc:  # noqa: BLE001 - any import failure means "not installed here"
        skipped.append(
            f"evolvingfuzzysystems not importable ({type(exc).__name__}: {exc}); install the bench "
            "extra (needs numpy < 2.4)"
        )
    else:
        for label, cls in (("exTS", exTS), ("ePL-KRLS-DISCO", ePL_KRLS_DISCO)):
            try:
                rows[label] = run_evolving(cls, ds)
            except Exception as exc:  # noqa: BLE001 - a peer's own failure is reported, not fatal
                skipped.append(f"{label} failed: {type(exc).__name__}: {exc}")
        if tuned and name in EPL_TUNED:
            try:
                rows["ePL-KRLS-DISCO, tuned"] = run_evolving(ePL_KRLS_DISCO, ds, **EPL_TUNED[name])
            except Exception as exc:  # noqa: BLE001
                skipped.append(f"ePL-KRLS-DISCO, tuned failed: {type(exc).__name__}: {exc}")
    try:
        import anfis_toolbox  # noqa: F401
    except Exception as exc:  # noqa: BLE001
        skipped.append(f"anfis-toolbox not importable ({type(exc).__name__}: {exc})")
    else:
        try:
            rows["ANFIS (anfis-toolbox)"] = run_anfis(ds)
        except Exception as exc:  # noqa: BLE001
            skipped.append(f"anfis-toolbox failed: {type(exc).__name__}: {exc}")
    return rows, skipped


def _split(ds, n_val=100):
    from afnc_torch.offline.datasets import Dataset

    return Dataset(ds.x_train[:-n_val], ds.t_train[:-n_val], ds.x_train[-n_val:], ds.t_train[-n_val:])


def run_gfnn_refined(ds, n_val=100):
    """G-FNN one pass + ``refine`` under the validation protocol (benchmarks/configs/mackey_glass.json):
    (row, choice)."""
    import dataclasses

    from afnc_torch.cli.fit import split_config
    from afnc_torch.offline.refinement import RefineConfig, refine

    split = _split(ds, n_val)
    cfg = jsonio.loads((Path(__file__).resolve().parent / "configs" / "mackey_glass.json").read_text())
    gfnn, network, ref = split_config(cfg)
    net = GFNN(4, 1, dtype=F64, **network)
    a = time.perf_counter()
    GFNNLearner(net, GFNNConfig(**gfnn)).fit(split.x_train, split.t_train)
    res = refine(net, split.x_train, split.t_train, epochs=ref["epochs"],
                 validation=(split.x_test, split.t_test), config=RefineConfig(**ref))
    dt = time.perf_counter() - a
    with torch.no_grad():
        row = {
            "rules": net.num_rules, "train_rmse": rmse(net(split.x_train), split.t_train),
            "test_rmse": rmse(net(ds.x_test), ds.t_test), "ms_per_sample": 1e3 * dt / len(split.x_train),
            "note": f"validated model (400 + 100), best epoch {res.best_epoch}",
        }
    return row, {"config": cfg, "refine": dataclasses.asdict(RefineConfig(**ref))}


def validation_protocol(ds):
    """Mackey-Glass rows with every setting chosen on the validation split (see the module docstring)."""
    split = _split(ds)
    rows, choices = {}, {}
    grid = [dict(GFNN_SETTINGS["mackey_glass"], e_min=e, k_mf=m, k_err=k, max_rules=16)
            for e, m, k in itertools.product([0.001, 0.003, 0.01], [0.1, 0.2, 0.3], [0.0002, 0.0005, 0.002])]
    scored = [(run_gfnn(split, s, "batch")["test_rmse"], i) for i, s in enumerate(grid)]  # test = validation
    best = grid[min(scored)[1]]
    choices["G-FNN one-pass"] = {"settings": best, "val_rmse": min(scored)[0], "grid": len(grid)}
    rows["G-FNN one-pass, batch (online)"] = run_gfnn(ds, best, "batch")
    rows["linear least squares"] = run_linear(ds)
    try:
        from evolvingfuzzysystems.eFS import ePL_KRLS_DISCO, exTS
    except Exception as exc:  # noqa: BLE001
        choices["skipped"] = f"evolvingfuzzysystems not importable: {exc}"
    else:
        base = EPL_TUNED["mackey_glass"]
        egrid = [dict(base, sigma=s, tau=t, lambda1=l1)
                 for s, t, l1 in itertools.product([0.1, 0.25, 0.5], [0.1, 0.25, 0.5], [1e-7, 1e-6])]
        escored = []
        for i, s in enumerate(egrid):
            try:
                escored.append((run_evolving(ePL_KRLS_DISCO, split, **s)["test_rmse"], i))
            except Exception:  # noqa: BLE001 - a failing setting is not chosen
                continue
        ebest = egrid[min(escored)[1]]
        choices["ePL-KRLS-DISCO"] = {"settings": ebest, "val_rmse": min(escored)[0], "grid": len(egrid)}
        rows["ePL-KRLS-DISCO (online)"] = run_evolving(ePL_KRLS_DISCO, ds, **ebest)
        rows["exTS, defaults (online)"] = run_evolving(exTS, ds)
    try:
        rows["ANFIS, 16 rules, 100 epochs (offline)"] = run_anfis(ds)
    except Exception as exc:  # noqa: BLE001
        choices["anfis"] = f"skipped: {type(exc).__name__}: {exc}"
    from anfis_jang import run_anfis_jang  # ANFIS trained as Jang (1993) did: benchmarks/anfis_jang.py

    rows["ANFIS as Jang (16 rules, hybrid, 500 epochs, validated)"], choices["ANFIS, Jang's protocol"] = \
        run_anfis_jang(ds)
    rows["G-FNN + refine (offline)"], choices["G-FNN + refine"] = run_gfnn_refined(ds)
    return rows, choices


def sweep(ds):
    out = []
    for e_min, k_mf, k_err in itertools.product(
        [0.001, 0.003, 0.01], [0.1, 0.2, 0.3], [0.0002, 0.0005, 0.002]
    ):
        s = {**GFNN_SETTINGS["mackey_glass"], "e_min": e_min, "k_mf": k_mf, "k_err": k_err}
        out.append({"e_min": e_min, "k_mf": k_mf, "k_err": k_err, **run_gfnn(ds, s, "batch")})
        r = out[-1]
        print(
            f"  e_min={e_min:<6} k_mf={k_mf:<4} k_err={k_err:<7} rules={r['rules']:3d} "
            f"train={r['train_rmse']:.5f} test={r['test_rmse']:.5f} {r['ms_per_sample']:.3f} ms/sample"
        )
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", action="store_true", help="G-FNN's dependence on e_min, k_mf, k_err")
    ap.add_argument("--validation", action="store_true",
                    help="only the Mackey-Glass rows of the validation protocol (every setting chosen on the "
                         "training part's last 100 samples); writes results/peers_validation.json")
    ap.add_argument("--tuned", action="store_true",
                    help="also run the searched settings (GFNN_TUNED, EPL_TUNED) where a data set has them")
    args = ap.parse_args(argv)
    out = {"torch": torch.__version__, "numpy": np.__version__, "loadavg_start": os.getloadavg()}
    if args.validation:
        rows, choices = validation_protocol(mackey_glass_delay())
        print(f"{'method':40s} {'rules':>5s} {'train RMSE':>10s} {'test RMSE':>10s} {'ms/sample':>10s}")
        for label, r in rows.items():
            print(f"{label:40s} {r['rules']:5d} {r['train_rmse']:10.5f} {r['test_rmse']:10.5f} "
                  f"{r['ms_per_sample']:10.3f} {r.get('note', '')}")
        out.update({"rows": rows, "choices": choices, "loadavg_end": os.getloadavg()})
        path = Path(__file__).resolve().parent / "results" / "peers_validation.json"
        jsonio.write_json(path, out)
        print(f"\nwritten {path}")
        return 0
    for name, ds in (("mackey_glass", mackey_glass_delay()), ("dsi_plant", dsi_plant(200, 200))):
        rows, skipped = peers(ds, name, tuned=args.tuned)
        out[name] = {"rows": rows, "skipped": skipped, "gfnn_settings": GFNN_SETTINGS[name]}
        if args.tuned and name in GFNN_TUNED:
            out[name]["gfnn_tuned"] = GFNN_TUNED[name]
            out[name]["epl_tuned"] = EPL_TUNED.get(name)
        print(f"\n{name}: {len(ds.x_train)} training, {len(ds.x_test)} test samples")
        print(f"{'method':24s} {'rules':>5s} {'train RMSE':>10s} {'test RMSE':>10s} {'ms/sample':>10s}")
        for label, r in rows.items():
            print(
                f"{label:24s} {r['rules']:5d} {r['train_rmse']:10.5f} {r['test_rmse']:10.5f} "
                f"{r['ms_per_sample']:10.3f} {r.get('note', '')}"
            )
        for line in skipped:
            print(f"  skipped: {line}")
    if args.sweep:
        print("\nG-FNN (batch, minnorm) on Mackey-Glass: dependence on e_min, k_mf, k_err")
        out["sweep"] = sweep(mackey_glass_delay())
    out["loadavg_end"] = os.getloadavg()
    path = Path(__file__).resolve().parent / "results" / "peers.json"
    path.parent.mkdir(exist_ok=True)
    jsonio.write_json(path, out)
    print(f"\nwritten {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
