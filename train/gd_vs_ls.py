"""Least squares vs gradient descent on the consequents of a trained model (docs/offline.md's GD rows).

Loads an exported model (its structure and LS consequents), regenerates the training and held-out data
from the config in its card, and fine-tunes W alone by Adam (a) from zeros and (b) from the LS solution,
with the same number of steps as ``afnc train-inverse``'s default fine-tune. Prints torque RMSE per joint
on the training data, the held-out arms and the ellipse, and writes them as JSON.

    python train/gd_vs_ls.py --model models/two_link_inverse --out runs/gd_vs_ls.json
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="models/two_link_inverse")
    p.add_argument("--epochs", type=int, default=3)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    from afnc_torch.checkpoints import load_model
    from afnc_torch.offline.training import (
        FineTuneConfig,
        TrainConfig,
        ellipse_data,
        excitation_chunks,
        finetune,
        torque_rmse,
    )

    ls, card = load_model(args.model)
    cfg = TrainConfig(**card["config"])

    def chunks():
        return excitation_chunks(cfg.excitation, dtype=cfg.torch_dtype)

    held = list(excitation_chunks(cfg.heldout, dtype=cfg.torch_dtype))
    ellipse = ellipse_data(disturbance=cfg.excitation.disturbance, dtype=cfg.torch_dtype)

    def scores(m):
        return {"train": torque_rmse(m, chunks()), "heldout": torque_rmse(m, held),
                "ellipse": torque_rmse(m, ellipse)}

    out = {"least_squares": scores(ls)}
    runs = {
        "gd_weights_from_zeros": FineTuneConfig(params="weights", init="zeros", lr=3e-2, epochs=args.epochs),
        "gd_weights_from_ls": FineTuneConfig(params="weights", init="ls", lr=3e-3, epochs=args.epochs),
    }
    for name, ft in runs.items():
        m = copy.deepcopy(ls)
        t0 = time.perf_counter()
        hist = finetune(m, chunks, ft)
        out[name] = {**scores(m), "steps": hist["steps"], "seconds": time.perf_counter() - t0}
    print(f"{'model':<24}{'train (N m)':>18}{'held-out':>18}{'ellipse':>18}")
    for name, r in out.items():
        cells = ["{:.2f} / {:.2f}".format(*r[k]) for k in ("train", "heldout", "ellipse")]
        print(f"{name:<24}" + "".join(f"{c:>18}" for c in cells))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        from afnc_torch import jsonio
        jsonio.write_json(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
