"""`afnc inspect MODEL`: a saved G-FNN's rules as IF-THEN text in the inputs' own names and units, and a
PNG of each input's membership functions (as Fig. 5 draws them for a run).

MODEL is an exported model stem (``models/two_link_inverse``: NAME.json + NAME.safetensors, as
``afnc train-inverse`` writes them). The names and units come from the model card (``data.inputs``,
``data.outputs``, ``data.units``), else x1..xr and y1..ys without units. Each rule's firing share is
taken on ``--data`` (a CSV or .npz with the inputs' columns, chosen by ``--inputs``), else on
``--samples`` points drawn uniformly over the card's input range (seed 0); the text says which.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .. import jsonio

__all__ = ["add_parser", "run", "rule_lines"]


def add_parser(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "inspect",
        help="print a saved model's rules as IF-THEN text and plot its membership functions",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("model", metavar="MODEL", help="exported model stem, e.g. models/two_link_inverse")
    p.add_argument("--data", default=None, help="CSV or .npz of inputs for the firing shares")
    p.add_argument("--inputs", default=None,
                   help="the --data file's input columns (comma-separated names or indices; default: all "
                   "but the last)")
    p.add_argument("--samples", type=int, default=10000,
                   help="without --data: uniform draws over the card's input range (default 10000)")
    p.add_argument("--plot", default=None,
                   help="PNG of the membership functions (default NAME_membership.png in the current "
                   "directory); 'none' for no plot")
    p.add_argument("--json", default=None, help="also write the rule table as JSON to this path")
    p.set_defaults(func=run)
    return p


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def _names_units(card: dict, r: int, s: int) -> tuple[list, list, list, list]:
    """Input and output names and units from the card's ``data`` section (defaults where absent)."""
    data = card.get("data") if isinstance(card.get("data"), dict) else {}
    units = data.get("units") if isinstance(data.get("units"), dict) else {}

    def listed(value, n, default):
        if isinstance(value, str):
            value = [value] * n
        if isinstance(value, list) and len(value) == n and all(isinstance(v, str) for v in value):
            return list(value)
        return default

    names = listed(data.get("inputs"), r, [f"x{i + 1}" for i in range(r)])
    outs = listed(data.get("outputs"), s, [f"y{o + 1}" for o in range(s)])
    in_units = listed(units.get("inputs"), r, [None] * r)
    return names, in_units, outs, listed(units.get("outputs"), s, [None] * s)


def rule_lines(table, units, out_names, out_units) -> list[str]:
    """The rules of a :class:`~afnc_torch.network.RuleTable` as IF-THEN lines (one rule per paragraph)."""
    lines = []
    r = len(table.names)
    for row, j in zip(table.rows(), range(table.num_rules)):
        share = "" if row["firing_share"] is None else f" (firing share {100 * row['firing_share']:.1f} %)"
        lines.append(f"Rule {j + 1}{share}:")
        conds = []
        for i, name in enumerate(table.names):
            u = f" {units[i]}" if units[i] else ""
            conds.append(f"{name} is about {_fmt(float(table.centers[j, i]))}{u} "
                         f"(width {_fmt(float(table.widths[j, i]))}{u})")
        lines.append("  IF " + "\n     AND ".join(conds))
        for o, out in enumerate(out_names):
            a = table.consequents[j, :, o].tolist()
            terms = [_fmt(a[0])]
            for i in range(len(a) - 1 if len(a) == r + 1 else 0):
                coef = a[1 + i]
                terms.append(f"{'-' if coef < 0 else '+'} {_fmt(abs(coef))} {table.names[i]}")
            u = f"  [{out_units[o]}]" if out_units[o] else ""
            lines.append(f"  {'THEN' if o == 0 else ' AND'} {out} = {' '.join(terms)}{u}")
    if table.normalize:
        lines.append("(normalised network: each output is the firing-weighted mean of the consequents)")
    else:
        lines.append("(each output is the sum over rules of the firing strength times the consequent, eq. 3)")
    return lines


def run(args: argparse.Namespace) -> int:
    import torch

    from ..checkpoints import find_model, load_model
    from ..viz import plot_membership_functions, save_figure

    if args.samples < 1:
        raise ValueError("--samples must be >= 1")
    model, card = load_model(args.model)
    r, s = model.in_features, model.out_features
    names, units, out_names, out_units = _names_units(card, r, s)
    rng = card.get("input_range") if isinstance(card.get("input_range"), dict) else None
    kw = {"dtype": model.centers.dtype}
    if args.data is not None:
        from ..offline.datasets import load_table

        x, _, cols, _ = load_table(args.data, args.inputs, None, model.centers.dtype)
        if x.shape[1] != r:
            raise ValueError(f"--data: {x.shape[1]} input columns {cols}, the model has {r} inputs")
        source = f"{x.shape[0]} samples of {args.data}"
        lo, hi = x.amin(0), x.amax(0)
    else:
        if rng is not None and len(rng.get("mins", [])) == r:
            lo, hi = torch.tensor(rng["mins"], **kw), torch.tensor(rng["maxs"], **kw)
            where = "the card's input range"
        else:  # (no range on the card: the rules' centres plus two widths)
            t = model.rule_table()
            lo = (t.centers - 2 * t.widths).amin(0).to(**kw)
            hi = (t.centers + 2 * t.widths).amax(0).to(**kw)
            where = "the rules' centres +- 2 widths"
        g = torch.Generator().manual_seed(0)
        x = lo + (hi - lo) * torch.rand(args.samples, r, generator=g, dtype=torch.float64).to(**kw)
        source = f"{args.samples} uniform draws over {where}"
    if rng is not None and len(rng.get("mins", [])) == r:
        lo, hi = torch.tensor(rng["mins"], **kw), torch.tensor(rng["maxs"], **kw)
    table = model.rule_table(x, names)
    stem = find_model(args.model)
    print(f"{stem}: {model.num_rules} rules, {r} inputs ({', '.join(names)}), {s} outputs "
          f"({', '.join(out_names)})")
    print(f"firing shares on {source}")
    print()
    print("\n".join(rule_lines(table, units, out_names, out_units)))
    if args.plot is None or args.plot.lower() != "none":
        path = Path(args.plot) if args.plot else Path(f"{Path(stem).name}_membership.png")
        title = f"{Path(stem).name}: membership functions ({model.num_rules} rules)"
        fig = plot_membership_functions(model, lo, hi, names=names, units=units, title=title)
        save_figure(fig, path)
        print(f"membership functions: {path}", file=sys.stderr)
    if args.json:
        jsonio.write_json(args.json, {"model": str(stem), "inputs": names, "input_units": units,
                                      "outputs": out_names, "output_units": out_units,
                                      "firing_data": source, "rules": table.rows()})
    return 0
