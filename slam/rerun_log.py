"""A 3D recording of a run with the Rerun SDK (``run_tum.py --rerun FILE.rrd``).

What is logged, per scheme (entity paths under ``world/<scheme>`` and ``metrics/<scheme>``,
timelines ``frame`` (index in the run) and ``time`` (the frame's time stamp)):

- ``world/<scheme>/camera``: the current camera pose (``Transform3D``) with a pinhole
  (``camera/image``, its intrinsics and the frame's JPEG-compressed image);
- ``world/<scheme>/points/weight``: the frame's tracked points (every ``stride``-th pixel)
  in the world, coloured by the scheme's per-point weight (log scale, viridis: bright =
  trusted); ``points/epistemic`` (NIW predictions): coloured by Trust3R's epistemic trace
  (magma: bright = uncertain);
- ``world/<scheme>/trajectory``: the estimated camera path so far; at the end
  ``trajectory_final`` (after the batch optimisation), ``keyframes`` and the pose-graph
  edges ``graph/odometry`` and ``graph/loops`` (loop closures in red);
- ``world/ground_truth``: the ground-truth path (static), placed in the run's world frame
  by aligning its first pose with the run's first frame (the estimate starts at identity);
- ``metrics/<scheme>/{inlier_fraction,rmse,ate_so_far,fps}``: per-frame scalars (RMS
  point residual of the tracking in metres; ``ate_so_far``: RMS position error so far
  against that origin-aligned ground truth, metres).

Nothing of this runs unless a recorder is given: the pipeline's per-frame hook is None by
default. Read a recording back with ``rerun.dataframe.load_recording(path)`` or view it with
``rerun FILE.rrd``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from slam.errors import SlamError
from slam.geometry import transform

log = logging.getLogger(__name__)

__all__ = ["RerunRecorder"]

APP_ID = "trust3r_slam"


def _colormap(values: np.ndarray, name: str) -> np.ndarray:
    """(N,) finite values -> (N, 3) uint8 colours of a matplotlib colormap over their
    2-98 % range (log-spaced inputs expected)."""
    from matplotlib import colormaps

    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(v, [2, 98])
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.full(v.shape, 0.5)
    return (colormaps[name](t)[:, :3] * 255).astype(np.uint8)


class RerunRecorder:
    """Records runs into a ``.rrd`` file and/or a live viewer (module docstring).

    Args:
        path: ``.rrd`` file to write (its folder must exist), or None.
        spawn: also start a viewer and stream to it (needs a display).
        groundtruth: (t (M,), T_w_c (M, 4, 4)) of the sequence, or None.
        stride: pixel stride of the logged points.
    """

    def __init__(self, path: str | Path | None = None, *, spawn: bool = False,
                 groundtruth: tuple[np.ndarray, np.ndarray] | None = None, stride: int = 6):
        try:
            import rerun as rr
        except ImportError:
            raise SlamError("--rerun needs the Rerun SDK, which is not installed: "
                            "pip install -e '.[viz]'") from None
        if path is None and not spawn:
            raise SlamError("RerunRecorder: give a path, spawn=True, or both")
        self._rr = rr
        self.rec = rr.RecordingStream(APP_ID)
        if path is not None:
            self.path = Path(path)
            self.rec.save(str(self.path))
        else:
            self.path = None
        if spawn:
            self.rec.spawn()
        self.stride = int(stride)
        self._gt = groundtruth
        self._gt_in_world: np.ndarray | None = None  # (M, 3) gt positions, run world frame
        self._gt_logged = False
        self._path_so_far: dict[str, list[np.ndarray]] = {}
        self._errors: dict[str, list[float]] = {}
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Y_DOWN, static=True)

    # ------------------------------------------------------------------ per frame

    def _align_groundtruth(self, stamp: float) -> None:
        from datasets.tum import interpolate_poses

        gt_t, gt_T = self._gt
        G0, ok = interpolate_poses(gt_t, gt_T, np.array([stamp]))
        if not ok[0]:
            return
        A = np.linalg.inv(G0[0])  # gt world -> run world (first frame = identity)
        self._gt_in_world = gt_T[:, :3, 3] @ A[:3, :3].T + A[:3, 3]
        self._gt_align = A
        self.rec.log("world/ground_truth", self._rr.LineStrips3D(
            [self._gt_in_world], colors=[[120, 120, 120]], radii=[0.003]), static=True)
        self._gt_logged = True

    def frame(self, scheme: str, frame, prediction, result, *,
              scheme_options: Mapping | None = None) -> None:
        """Log one frame of ``scheme``'s run: ``frame`` (``datasets.frame.Frame``),
        ``prediction`` (the prepared ``Prediction`` it tracked on) and ``result``
        (``slam.pipeline.FrameResult``)."""
        from slam.map_fusion import observation_variance

        rr, rec = self._rr, self.rec
        first = scheme not in self._path_so_far
        if first:
            self._path_so_far[scheme] = []
            self._errors[scheme] = []
            if self._gt is not None and not self._gt_logged:
                self._align_groundtruth(result.stamp)
        n = len(self._path_so_far[scheme])
        rec.set_time("frame", sequence=n)
        rec.set_time("time", timestamp=float(result.stamp))
        T = np.asarray(result.T_w_c, dtype=np.float64)
        base = f"world/{scheme}"
        rec.log(f"{base}/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
        H, W = np.asarray(frame.depth).shape[:2]
        rec.log(f"{base}/camera/image", rr.Pinhole(image_from_camera=np.asarray(frame.K),
                                                   resolution=[W, H]))
        rec.log(f"{base}/camera/image", rr.Image(np.ascontiguousarray(frame.rgb)).compress(
            jpeg_quality=70))
        s = self.stride
        sub = np.zeros(np.asarray(prediction.valid).shape, dtype=bool)
        sub[::s, ::s] = True
        v, u = np.nonzero(np.asarray(prediction.valid) & sub)
        if v.size:
            fields = prediction.sample(v, u)
            fields.pop("valid", None)
            var, ok = observation_variance(scheme, fields, scheme_options)
            pts = np.asarray(prediction.points, dtype=np.float64)[v, u]
            world = transform(T, pts)
            if ok.any():
                rec.log(f"{base}/points/weight", rr.Points3D(
                    world[ok], colors=_colormap(-np.log(var[ok]), "viridis"), radii=[0.004]))
            if {"kappa", "nu", "L"} <= set(fields):
                from uncertainty import niw

                epi = niw.decompose(fields["kappa"], fields["nu"], fields["L"],
                                    check=False).readout("epistemic")
                good = np.isfinite(epi) & (epi > 0)
                if good.any():
                    rec.log(f"{base}/points/epistemic", rr.Points3D(
                        world[good], colors=_colormap(np.log(epi[good]), "magma"),
                        radii=[0.004]))
        self._path_so_far[scheme].append(T[:3, 3].copy())
        rec.log(f"{base}/trajectory", rr.LineStrips3D(
            [np.asarray(self._path_so_far[scheme])], radii=[0.004]))
        metrics = f"metrics/{scheme}"
        tr = result.tracking
        if tr is not None:
            rec.log(f"{metrics}/inlier_fraction", rr.Scalars(float(tr.inlier_fraction)))
            if np.isfinite(tr.rmse):
                rec.log(f"{metrics}/rmse", rr.Scalars(float(tr.rmse)))
        if result.seconds > 0:
            rec.log(f"{metrics}/fps", rr.Scalars(1.0 / float(result.seconds)))
        if self._gt_in_world is not None:
            from datasets.tum import interpolate_poses

            G, ok = interpolate_poses(self._gt[0], self._gt[1], np.array([result.stamp]))
            if ok[0]:
                g = self._gt_align[:3, :3] @ G[0, :3, 3] + self._gt_align[:3, 3]
                self._errors[scheme].append(float(np.sum((T[:3, 3] - g) ** 2)))
                rec.log(f"{metrics}/ate_so_far",
                        rr.Scalars(float(np.sqrt(np.mean(self._errors[scheme])))))

    # ------------------------------------------------------------------ end of a run

    def finish(self, scheme: str, result) -> None:
        """Log the optimised trajectory, keyframes and pose-graph edges of a finished run
        (``slam.pipeline.RunResult``) at its last frame."""
        rr, rec = self._rr, self.rec
        base = f"world/{scheme}"
        rec.set_time("frame", sequence=max(0, len(result.timestamps) - 1))
        rec.set_time("time", timestamp=float(result.timestamps[-1]))
        rec.log(f"{base}/trajectory_final", rr.LineStrips3D(
            [np.asarray(result.T_w_c)[:, :3, 3]], colors=[[30, 144, 255]], radii=[0.004]))
        kf = result.keyframe_poses
        if kf:
            rec.log(f"{base}/keyframes", rr.Points3D(
                np.stack([T[:3, 3] for T in kf.values()]), colors=[[255, 200, 0]],
                radii=[0.012], labels=[str(k) for k in kf]))
        for kind, colour in (("odometry", [200, 200, 200]), ("loop", [230, 30, 30])):
            strips = [np.stack([kf[i][:3, 3], kf[j][:3, 3]])
                      for i, j, k in (result.edges or ()) if k == kind and i in kf and j in kf]
            name = "loops" if kind == "loop" else kind
            if strips:
                rec.log(f"{base}/graph/{name}", rr.LineStrips3D(strips, colors=[colour],
                                                                radii=[0.003]))
        self._path_so_far.pop(scheme, None)

    def close(self) -> None:
        """Flush and close the recording (the file is complete after this)."""
        self.rec.flush()
        self.rec.disconnect()
