#!/usr/bin/env python
"""Fit the dense-information calibration ``backend.info_scale`` on TRAINING data.

    python benchmarks/calibrate_covariance.py --out benchmarks/tuning \
        [--sequences SPEC ...] [--predictor trust3r] [--scheme SCHEME]

Dense per-point terms are correlated, so their summed Gauss-Newton information is
over-confident by an unknown factor; ``info_scale`` deflates every dense edge and every
frame's tracking information by one scalar. Its value decides what the pose covariances
mean (``slam.covariance``): this script chooses it so that they are calibrated.

Method. Run the default scheme (or ``--scheme``) at the current ``info_scale`` s0 on each
training sequence and compute the NEES of relative pose errors over consecutive frames and
1 s intervals (joint marginals, ``slam.covariance``). To first order every covariance is
proportional to 1 / info_scale, so the NEES is proportional to it; the fitted value puts the
95th percentile of the NEES at the chi-square(6) 95 % bound (12.59), per (sequence,
interval), and takes the geometric mean over them:

    s* = geomean_{seq, interval}( s0 * 12.59 / q95(NEES) ).

The 95th percentile, not the mean, because the target is coverage (85-99 % of intervals
inside the bound) and a mean is dominated by a few ground-truth glitches. Then every
sequence is run again at s* (the optimum moves a little: loop kernels, the first prior) and
the calibration is reported there. The shared fr1_rpy subset and the 7-Scenes held-out range
(700-999) are test data: refused. Writes covariance_calibration.json / .md into --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.tune_tracking import DEFAULT_SEQUENCES, open_spec  # noqa: E402

DOF = 6


def _run(seq, predictor, config):
    from slam.covariance import nees_report
    from slam.evaluation import evaluate
    from slam.pipeline import run_slam

    res = run_slam(seq, predictor, config)
    gt_t, gt_T = seq.groundtruth
    reports = {name: nees_report(pairs, gt_t, gt_T, name)
               for name, pairs in res.relative_covariances.items()}
    ate = evaluate(res.timestamps, res.T_w_c, gt_t, gt_T).ate_rmse
    return reports, float(ate), res


def main(argv=None) -> int:
    from scipy.stats import chi2

    from slam.experiment import CachedPredictor
    from slam.pipeline import PipelineConfig, with_scheme
    from uncertainty import weights
    from uncertainty.predictors import make_predictor

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sequences", nargs="+", default=list(DEFAULT_SEQUENCES))
    p.add_argument("--predictor", default="trust3r")
    p.add_argument("--scheme", default=None, help="default: the predictor's default scheme")
    p.add_argument("--info-scale", type=float, default=None,
                   help="starting value s0 (default: the shipped backend.info_scale)")
    p.add_argument("--out", default="benchmarks/tuning")
    p.add_argument("--cache", default=str(REPO / "cache"))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = PipelineConfig()
    s0 = args.info_scale or base.backend.info_scale
    bound = float(chi2.ppf(0.95, DOF))
    predictor = make_predictor(args.predictor)
    rows, fits, seqs = [], [], {}
    t_start = time.perf_counter()
    for spec in args.sequences:
        seq, name = open_spec(spec, Path(args.cache))
        cached = CachedPredictor(predictor, len(seq))
        seqs[name] = (seq, cached)
        scheme = args.scheme or weights.default_scheme(cached.predict(seq[0]))
        config = with_scheme(dataclasses.replace(
            base, backend=dataclasses.replace(base.backend, info_scale=s0)), scheme)
        reports, ate, _ = _run(seq, cached, config)
        for interval, rep in reports.items():
            q95 = float(np.percentile(rep.nees, 95)) if rep.nees.size else float("nan")
            fit = s0 * bound / q95 if q95 > 0 else float("nan")
            fits.append(fit)
            rows.append({"sequence": name, "scheme": scheme, "interval": interval,
                         "info_scale": s0, "ate_rmse": ate, "q95_nees": q95,
                         "fitted_info_scale": fit, **rep.summary()})
            print(f"{name} {interval}: s0={s0:g} NEES/dof mean {rows[-1]['nees_mean']:.3f} "
                  f"inside95 {rows[-1]['nees_inside_95']:.2f} -> s* {fit:.4g}", flush=True)
    good = [f for f in fits if np.isfinite(f) and f > 0]
    if not good:
        print("error: no finite NEES on the training sequences", file=sys.stderr)
        return 1
    s_fit = float(np.exp(np.mean(np.log(good))))
    print(f"fitted info_scale {s_fit:.4g} (geometric mean of {len(good)})", flush=True)
    check = []
    for name, (seq, cached) in seqs.items():
        scheme = args.scheme or weights.default_scheme(cached.predict(seq[0]))
        config = with_scheme(dataclasses.replace(
            base, backend=dataclasses.replace(base.backend, info_scale=s_fit)), scheme)
        reports, ate, _ = _run(seq, cached, config)
        for interval, rep in reports.items():
            check.append({"sequence": name, "scheme": scheme, "interval": interval,
                          "info_scale": s_fit, "ate_rmse": ate, **rep.summary()})
    result = {"command": "python benchmarks/calibrate_covariance.py "
                         + " ".join(shlex.quote(a) for a in (argv or sys.argv[1:])),
              "predictor": args.predictor, "s0": s0, "bound_95": bound,
              "fitted_info_scale": s_fit, "fit_rows": rows, "check_rows": check,
              "seconds": time.perf_counter() - t_start}
    (out / "covariance_calibration.json").write_text(json.dumps(result, indent=2) + "\n")
    lines = [
        "# Calibration of the dense information (`backend.info_scale`), training data only",
        "", f"Command: `{result['command']}` ({result['seconds'] / 60:.0f} min on 2 cores).",
        "", f"Predictor `{args.predictor}`, its default scheme; fitted "
        f"**info_scale = {s_fit:.4g}** from s0 = {s0:g}: per (sequence, interval) the value "
        "that puts the NEES's 95th percentile at the chi-square(6) 95 % bound, geometric "
        "mean over them (method in the script's docstring).", "",
        "| sequence | interval | info_scale | ATE (m) | NEES/dof mean | median | inside 95 % "
        "| intervals |", "|---|---|---|---|---|---|---|---|"]
    for r in rows + check:
        lines.append(f"| {r['sequence']} | {r['interval']} | {r['info_scale']:.4g} | "
                     f"{r['ate_rmse']:.4f} | {r['nees_mean']:.3f} | {r['nees_median']:.3f} | "
                     f"{r['nees_inside_95']:.3f} | {r['nees_intervals']} |")
    (out / "covariance_calibration.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
