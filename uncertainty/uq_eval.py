"""Uncertainty evaluation of the embedded predictor and its baselines (TRUST3R.md section 8).

On held-out synthetic frames (``training.TEST_DATA``, seeds disjoint from training and
validation) every method of ``trust3r_predictor.METHODS`` is scored per image, then the
per-image numbers are averaged over the dataset:

- AURC, AUSE, Spearman rho between the scalar uncertainty and the error, MAE, RMSE, where
  the error is ||x_hat - x*|| after a per-image Sim(3) (Umeyama) alignment of the method's
  mean onto the ground-truth points (``metrics.alignment_errors``);
- NLL of the ground-truth points in the raw (unaligned) camera frame, nats per point (3D
  densities: NIW Student-t, diagonal Gaussian, product of per-axis NIG Student-t);
- transparent-object reliability: AUROC of the uncertainty for the glass boundary ring
  (``metrics.ring_mask``), over images that contain glass;
- readout ablation (aleatoric / epistemic / total traces) and the gated-residual ablation
  (``trust3r_x0``, trained without the gated residual);
- latency: ms per 320x240 frame (batch 1) of the backbone and of each head, fp32 (and the
  backbone under bf16 autocast), median of repeats, in the current torch thread setting.

All methods share the same validity mask: ground truth present (``gt_depth`` > 0) and
the backbone point finite.

CLI: ``python -m uncertainty.uq_eval --out benchmarks/uq`` writes results.json and
risk_coverage.png there. ``--real`` scores the same metrics on the real TUM fr1_rpy subset
against pseudo ground truth (``datasets.pseudo_gt``: the sensor depth of every frame fused
with the ground-truth poses, rendered back into every 5th frame) and writes
results_real.json; there the ground truth is valid only where the fused surface is hit.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from datasets.errors import Trust3RError
from datasets.synthetic_scene import Material
from uncertainty import metrics
from uncertainty.torch_dist import gaussian_nll, nig_nll, niw_logpdf
from uncertainty.training import TEST_DATA, FrameSet, frames_to_tensors, gt_points
from uncertainty.trust3r_predictor import (
    METHODS,
    NIW_METHODS,
    READOUTS,
    MethodOutput,
    load_backbone,
    load_head,
    run_method,
)

logger = logging.getLogger(__name__)


DEFAULT_REAL_DIR = "../shared/data/tum/rgbd_dataset_freiburg1_rpy_first200"
TEST_FRAMES = TEST_DATA.frames


@dataclass(frozen=True)
class RealDataConfig:
    """How the real frames and their pseudo ground truth are made (``load_real_frames``).

    Attributes:
        size: (width, height) pixels the frames are undistorted and resized to.
        eval_stride: score every ``eval_stride``-th frame.
        max_frames: frames read (and all fused), None for all.
        voxel: m, TSDF voxel edge.
        sdf_trunc: m, TSDF truncation.
        depth_trunc: m, sensor depth beyond this is not fused.
    """

    size: tuple[int, int] = (320, 240)
    eval_stride: int = 5
    max_frames: int | None = None
    voxel: float = 0.01
    sdf_trunc: float = 0.04
    depth_trunc: float = 3.0


def load_real_frames(path: str | Path, config: RealDataConfig = RealDataConfig()) -> FrameSet:
    """Real TUM frames with pseudo-ground-truth depth, as a ``FrameSet``.

    All frames' sensor depth is fused at the ground-truth pose of its depth time stamp;
    the fused surface is ray-cast into every ``eval_stride``-th frame. ``gt_depth`` is that
    rendering (m, 0 where the surface was not hit), ``material`` is None.
    """
    from datasets import pseudo_gt
    from datasets.tum import TumSequence

    seq = TumSequence(path, undistort=True, resize=config.size, max_frames=config.max_frames)
    frames = list(seq)
    T_w_c = pseudo_gt.poses_at_depth_time(seq)
    mesh = pseudo_gt.fuse_tsdf(frames, voxel=config.voxel, sdf_trunc=config.sdf_trunc,
                               depth_trunc=config.depth_trunc, T_w_c=T_w_c)
    scene = pseudo_gt.make_scene(mesh)
    keep = [k for k in range(0, len(frames), config.eval_stride) if T_w_c[k] is not None]
    if not keep:
        raise Trust3RError(f"{path}: no frame with a ground-truth pose to evaluate")
    w, h = config.size
    gt = [pseudo_gt.render_depth(scene, frames[k].K, T_w_c[k], w, h) for k in keep]
    return FrameSet(
        rgb=np.stack([frames[k].rgb for k in keep]),
        depth=np.stack([frames[k].depth.astype(np.float32) for k in keep]),
        gt_depth=np.stack(gt), K=np.stack([frames[k].K.astype(np.float32) for k in keep]),
        material=None, names=tuple(f"{seq.name}/{k}" for k in keep))


@dataclass(frozen=True)
class UQEvalConfig:
    """Options of ``evaluate``.

    Attributes:
        methods: subset of ``METHODS``.
        n_grid: grid intervals of AURC / AUSE.
        batch: frames per backbone batch.
        latency_repeats: timed repeats per method (after 2 warm-up runs); 0 skips latency.
        ring_radius: pixels of the transparent-object boundary ring.
    """

    methods: tuple[str, ...] = METHODS
    n_grid: int = metrics.DEFAULT_N_GRID
    batch: int = 4
    latency_repeats: int = 15
    ring_radius: int = 3


def _nll_map(method: str, out: MethodOutput, x_gt: torch.Tensor, head_out=None
             ) -> torch.Tensor | None:
    """(B, H, W) per-point NLL (nats) of x_gt in the raw frame, or None (backbone)."""
    if method in NIW_METHODS:
        return -niw_logpdf(x_gt, out.points, out.kappa, out.nu, out.L)
    if method in ("hetero", "mc_dropout", "ensemble"):
        return gaussian_nll(x_gt, out.points, out.var_axes)
    if method == "nig":
        return nig_nll(x_gt, head_out.gamma, head_out.v, head_out.alpha, head_out.beta).sum(-1)
    return None


def _image_report(points: np.ndarray, x_gt: np.ndarray, mask: np.ndarray,
                  unc: dict[str, np.ndarray], nll: np.ndarray | None,
                  glass: np.ndarray | None, config: UQEvalConfig
                  ) -> tuple[dict[str, dict[str, float]], dict[str, np.ndarray]]:
    """Per-image metrics for each readout; also the risk-coverage curve per readout."""
    err = metrics.alignment_errors(points[mask], x_gt[mask])
    reports, curves = {}, {}
    ring = None
    if glass is not None and glass.any():
        ring = metrics.ring_mask(glass, config.ring_radius) & mask
        if not ring.any() or ring[mask].all():
            ring = None
    for name, u in unc.items():
        r = metrics.per_image_report(err, u[mask], config.n_grid)
        r["nll"] = float(np.mean(nll[mask])) if nll is not None else float("nan")
        r["glass_auroc"] = (metrics.auroc(u[mask], ring[mask]) if ring is not None
                            else float("nan"))
        reports[name] = r
        curves[name] = metrics.risk_coverage_curve(err, u[mask], config.n_grid)[1]
    return reports, curves


@torch.inference_mode()
def evaluate(frames: FrameSet, *, checkpoint_dir: str | Path | None = None,
             config: UQEvalConfig = UQEvalConfig(),
             progress: Callable[[int], object] | None = None) -> dict:
    """Score every method on ``frames`` (see the module docstring).

    Returns:
        dict with "rows" {row: averaged metrics}, "curves" {row: mean risk curve (list)},
        "latency_ms" {name: ms}, "n_frames". Row names are ``method/readout``.
    """
    backbone = load_backbone(checkpoint_dir)
    heads = {m: load_head(m, checkpoint_dir)[0] for m in config.methods if m != "backbone"}
    per_row: dict[str, list[dict]] = {}
    curves: dict[str, list[np.ndarray]] = {}
    glass_id = int(Material.GLASS)
    for start in range(0, len(frames), config.batch):
        idx = slice(start, min(start + config.batch, len(frames)))
        rgb, depth, gt, K = frames_to_tensors(frames, idx)
        bb = backbone(rgb, depth, K)
        x_gt, valid = gt_points(gt, K, backbone.config.max_depth)
        mask = valid & torch.isfinite(bb.points).all(-1)
        for method in config.methods:
            head = heads.get(method)
            head_out = head(bb.features, bb.points, bb.fine) if method == "nig" else None
            out = run_method(method, bb, head)
            nll = _nll_map(method, out, x_gt, head_out)
            for b in range(rgb.shape[0]):
                glass = (None if frames.material is None
                         else frames.material[start + b] == glass_id)
                reports, rc = _image_report(
                    out.points[b].numpy(), x_gt[b].numpy(), mask[b].numpy(),
                    {k: v[b].numpy() for k, v in out.unc.items()},
                    None if nll is None else nll[b].numpy(), glass, config)
                for readout, r in reports.items():
                    per_row.setdefault(f"{method}/{readout}", []).append(r)
                    curves.setdefault(f"{method}/{readout}", []).append(rc[readout])
        if progress is not None:
            progress(rgb.shape[0])
    rows = {k: metrics.average_reports(v, skip_nan=True) for k, v in per_row.items()}
    result = {
        "n_frames": len(frames),
        "rows": rows,
        "curves": {k: np.mean(v, axis=0).tolist() for k, v in curves.items()},
        "latency_ms": measure_latency(backbone, heads, frames, config) if
        config.latency_repeats else {},
    }
    return result


def _interleaved_median_ms(fns: dict[str, Callable[[], object]], repeats: int
                           ) -> dict[str, float]:
    """Median ms of each callable, timed in rounds (each round runs every callable once), so
    that drifts in machine load hit all of them alike and their ratios stay meaningful."""
    for fn in fns.values():
        fn()
        fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return {name: 1e3 * float(np.median(v)) for name, v in times.items()}


@torch.inference_mode()
def measure_latency(backbone, heads: dict, frames: FrameSet, config: UQEvalConfig
                    ) -> dict[str, float]:
    """Median ms per frame (batch 1, the first frame's size): backbone fp32 and bf16, and
    each method's heads on the backbone output (fp32), timed interleaved (see
    ``_interleaved_median_ms``); ``head_<method>_ratio`` is head / backbone fp32."""
    rgb, depth, _, K = frames_to_tensors(frames, slice(0, 1))
    bb = backbone(rgb, depth, K)

    def bf16():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return backbone(rgb, depth, K)

    fns: dict[str, Callable[[], object]] = {
        "backbone_fp32": lambda: backbone(rgb, depth, K),
        "backbone_bf16": bf16,
        "head_backbone_conf": lambda: run_method("backbone", bb, None),
    }
    for method, head in heads.items():
        # What the predictor runs (no closed-form readouts), then with the readouts.
        fns[f"head_{method}"] = lambda m=method, h=head: run_method(m, bb, h, readouts=False)
        if method == "trust3r":
            fns["head_trust3r_with_readouts"] = lambda h=head: run_method("trust3r", bb, h)
    out = _interleaved_median_ms(fns, config.latency_repeats)
    for name in list(out):
        if name.startswith("head_"):
            out[f"{name}_ratio"] = out[name] / out["backbone_fp32"]
    out["torch_threads"] = float(torch.get_num_threads())
    return out


# --------------------------------------------------------------------------- report


def markdown_table(result: dict) -> str:
    """The averaged rows as a Markdown table (metres, nats; rho and AUROC unitless)."""
    keys = ("aurc", "ause", "spearman", "nll", "mae", "rmse", "glass_auroc")
    lines = ["| method / readout | AURC (m) | AUSE (m) | Spearman | NLL | MAE (m) | RMSE (m) "
             "| glass AUROC |", "|---" * (len(keys) + 1) + "|"]
    for row, r in result["rows"].items():
        cells = [f"{r[k]:.4f}" if np.isfinite(r[k]) else "-" for k in keys]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_risk_coverage(curves: dict[str, list[float]], rows: list[str], path: str | Path
                       ) -> None:
    """Mean risk-coverage curves of ``rows`` into an image file (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for row in rows:
        risk = np.asarray(curves[row])
        ax.plot(np.linspace(0, 1, risk.size), risk, label=row)
    ax.set_xlabel("coverage")
    ax.set_ylabel("mean aligned error of kept pixels (m)")
    ax.set_title("Risk-coverage, held-out synthetic frames")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m uncertainty.uq_eval",
                                description="UQ metrics of the embedded Trust3R predictor "
                                            "and baselines on held-out synthetic frames.")
    p.add_argument("--data-dir", default="cache/train_data", help="synthetic data cache")
    p.add_argument("--checkpoints", default=None, help="checkpoint folder (default: shipped)")
    p.add_argument("--out", default="benchmarks/uq", help="folder for results.json and plots")
    p.add_argument("--methods", default=",".join(METHODS))
    p.add_argument("--max-frames", type=int, default=None, help="frames per test sequence")
    p.add_argument("--test-frames", type=int, default=TEST_FRAMES,
                   help="frames generated per held-out synthetic sequence (%(default)s; "
                        "the report uses the default)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--latency-repeats", type=int, default=UQEvalConfig.latency_repeats)
    p.add_argument("--real", action="store_true",
                   help="evaluate on the real TUM fr1_rpy subset against TSDF pseudo ground "
                        "truth; writes results_real.json (no plot, no latency)")
    p.add_argument("--real-dir", default=DEFAULT_REAL_DIR, help="real TUM sequence folder")
    p.add_argument("--real-stride", type=int, default=RealDataConfig.eval_stride,
                   help="score every n-th real frame (all are fused)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    from uncertainty.training import ensure_synthetic_data, load_synthetic_frames

    args = _parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(args.threads)
    try:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        for m in methods:
            if m not in METHODS:
                raise Trust3RError(f"unknown method {m!r}; valid: {', '.join(METHODS)}")
        if args.real:
            real_config = RealDataConfig(eval_stride=args.real_stride,
                                         max_frames=args.max_frames)
            frames = load_real_frames(args.real_dir, real_config)
        else:
            if args.test_frames < 1:
                raise Trust3RError(f"--test-frames must be >= 1, got {args.test_frames}")
            spec = replace(TEST_DATA, frames=args.test_frames)
            folders = ensure_synthetic_data(args.data_dir, spec)
            frames = load_synthetic_frames(folders, max_frames=args.max_frames)
        config = UQEvalConfig(methods=methods,
                              latency_repeats=0 if args.real else args.latency_repeats)
        with tqdm(total=len(frames), desc="uq_eval", unit="frame") as bar:
            result = evaluate(frames, checkpoint_dir=args.checkpoints, config=config,
                              progress=bar.update)
    except Trust3RError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    result["readouts"] = {m: list(READOUTS[m]) for m in methods}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.real:
        gt_valid = frames.gt_depth > 0
        result["data"] = {
            "sequence": str(args.real_dir), "frames": list(frames.names),
            "n_frames": len(frames), "pseudo_gt": asdict(real_config),
            "pseudo_gt_valid_fraction": float(gt_valid.mean()),
            "sensor_valid_fraction": float((frames.depth > 0).mean()),
            "median_abs_sensor_minus_pseudo_gt_m": float(np.median(np.abs(
                frames.depth - frames.gt_depth)[gt_valid & (frames.depth > 0)])),
        }
        (out / "results_real.json").write_text(json.dumps(result, indent=2) + "\n")
        print(markdown_table(result))
        print(json.dumps(result["data"], indent=2))
        return 0
    result["data"] = {"seeds": list(TEST_DATA.seeds), "frames_per_seq": args.test_frames,
                      "fps": TEST_DATA.fps, "n_frames": len(frames)}
    (out / "results.json").write_text(json.dumps(result, indent=2) + "\n")
    default_rows = [f"{m}/{READOUTS[m][0]}" for m in methods]
    plot_risk_coverage(result["curves"], default_rows, out / "risk_coverage.png")
    print(markdown_table(result))
    print(json.dumps(result["latency_ms"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
