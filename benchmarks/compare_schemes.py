#!/usr/bin/env python
"""Paired comparison of weighting schemes over sequences and seeds (the protocol).

    python benchmarks/compare_schemes.py --sequences SPEC [SPEC ...] --seeds 0,1,2
        --schemes conf,niw_epi,... --reference conf --out DIR
        [--max-frames N] [--predictor trust3r]

The same command as ``trust3r-compare`` (``trust3r_cli.main_compare``; the protocol itself
is ``slam.protocol``, its sequence entries and statistics ``slam.comparison``), kept as the
benchmark script that recorded the runs in ``benchmarks/protocol/``: their ``compare.md``
name this command line.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from trust3r_cli import main_compare  # noqa: E402

PROG = "python benchmarks/compare_schemes.py"


def parse_args(argv=None):
    return main_compare.parse_args(argv, prog=PROG)


def main(argv=None) -> int:
    return main_compare.main(argv, prog=PROG)


if __name__ == "__main__":
    sys.exit(main())
