#!/usr/bin/env python
"""Pool paired protocol runs of several ``compare_schemes`` folders into one selection table.

    python benchmarks/pool_selection.py DIR [DIR ...] --reference sensor [--out FILE.md]

Each sequence weighs once: per sequence, the mean over its runs (seeds) of each scheme's
ATE RMSE, per-frame and per-second translation RPE as ratios to the reference run on the
same frames; then the geometric mean of those per-sequence ratios over the sequences. The
selection rule of ``benchmarks/protocol/train_select_more`` (stated before its runs): the
lowest geometric-mean ATE ratio wins, the reference included (its ratio is 1).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

METRICS = ("ate_rmse", "rpe_trans_rmse", "rpe_trans_rmse_per_s")


def per_sequence_ratios(folders: list[Path], reference: str) -> dict[str, dict[str, list[float]]]:
    """{sequence: {scheme: [mean ratio per metric]}} over every run under ``folders``."""
    from datasets.errors import DatasetError

    out: dict[str, dict[str, list[float]]] = {}
    for folder in folders:
        runs = sorted(folder.glob("*/*/results.json"))
        if not runs:
            raise DatasetError(f"{folder}: no <sequence>/<seed>/results.json in it")
        by_seq: dict[str, list[dict]] = {}
        for path in runs:
            schemes = json.loads(path.read_text())["schemes"]
            if reference not in schemes:
                raise DatasetError(f"{path}: no run of the reference scheme {reference!r}")
            by_seq.setdefault(path.parent.parent.name, []).append(schemes)
        for seq, seed_runs in by_seq.items():
            if seq in out:
                raise DatasetError(f"sequence {seq} appears in more than one folder")
            names = set.intersection(*(set(r) for r in seed_runs))
            out[seq] = {
                name: [sum(r[name][m] / r[reference][m] for r in seed_runs) / len(seed_runs)
                       for m in METRICS]
                for name in sorted(names) if all("ate_rmse" in r[name] for r in seed_runs)}
    return out


def table(ratios: dict[str, dict[str, list[float]]], reference: str) -> str:
    """Markdown: per-sequence ATE ratios and the geometric means, best first."""
    seqs = sorted(ratios)
    schemes = sorted(set.intersection(*(set(v) for v in ratios.values())))
    geo = {s: [math.exp(sum(math.log(ratios[q][s][k]) for q in seqs) / len(seqs))
               for k in range(len(METRICS))] for s in schemes}
    order = sorted(schemes, key=lambda s: geo[s][0])
    lines = [f"ATE ratio to `{reference}` per sequence (mean over its runs) and geometric means "
             f"over the {len(seqs)} sequences (each weighs once); < 1 is better.", "",
             "| scheme | " + " | ".join(seqs) + " | geo. mean ATE | geo. mean RPE / frame "
             "| geo. mean RPE / s |",
             "|---|" + "---:|" * (len(seqs) + 3)]
    for s in order:
        cells = [f"{ratios[q][s][0]:.3f}" for q in seqs]
        g = geo[s]
        lines.append(f"| {s} | " + " | ".join(cells) + f" | **{g[0]:.3f}** | {g[1]:.3f} | "
                     f"{g[2]:.3f} |")
    lines += ["", f"Lowest geometric-mean ATE: `{order[0]}`."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from datasets.cli import ArgumentParser, run_cli

    p = ArgumentParser(prog="python benchmarks/pool_selection.py",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", help="compare_schemes output folders")
    p.add_argument("--reference", default="sensor")
    p.add_argument("--out", help="also write the table to this Markdown file")
    args = p.parse_args(argv)

    def body(_argv) -> int:
        text = table(per_sequence_ratios([Path(f) for f in args.folders], args.reference),
                     args.reference)
        print(text, end="")
        if args.out:
            Path(args.out).write_text(text)
        return 0

    return run_cli(body, argv)


if __name__ == "__main__":
    sys.exit(main())
