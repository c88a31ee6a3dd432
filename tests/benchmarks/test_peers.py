"""Open3D peer baselines: transform conventions on a ray-cast synthetic room, failure
handling, timing fields, the CLI, and sane accuracy on real fr1_rpy frames."""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest

from benchmarks.peers import (
    PEER_SPECS,
    PEERS,
    BenchmarkError,
    ColoredIcpConfig,
    IcpConfig,
    RgbdKeyframeConfig,
    RgbdOdometryConfig,
    colored_icp,
    get_peer,
    icp_point_to_plane,
    main,
    o3d_colored_icp,
    o3d_icp_point_to_plane,
    o3d_rgbd_hybrid,
    o3d_rgbd_hybrid_kf,
    rgbd_odometry,
    run_peer,
    track,
    track_peer,
)
from datasets.frame import Frame
from slam.geometry import pose_distance, se3_exp, se3_inv, transform, unproject

# ------------------------------------------------------------------ synthetic scene

W, H = 320, 240
K = np.array([[260.0, 0.0, 159.3], [0.0, 259.0, 119.7], [0.0, 0.0, 1.0]])
# Inside of an axis-aligned room, world metres: x in [-0.7, 0.7], y (down) in [-0.5, 0.5],
# z in [-0.6, 1.6] (desk-scale depths, 0.8-1.5 m). The cameras see the far wall, the
# ceiling and both side walls: normals that span R^3, so point-to-plane ICP is well posed.
ROOM_MIN = np.array([-0.7, -0.5, -0.6])
ROOM_MAX = np.array([0.7, 0.5, 1.6])
# Solid texture: smooth sinusoids of the world point (wavelengths 0.17-0.6 m), so every view
# agrees on a surface point's colour and the photometric terms have gradients everywhere.
_TEX_DIRS = np.array(
    [[1.0, 0.3, 0.5], [-0.4, 1.0, 0.2], [0.2, -0.5, 1.0], [0.7, 0.7, -0.3], [-0.6, 0.2, 0.8]]
)
_TEX_WAVELENGTHS = np.array([0.6, 0.35, 0.45, 0.17, 0.25])
_TEX_PHASES = np.array([0.3, 1.1, 2.0, 0.7, 2.6])
_TEX_MIX = np.array(
    [[0.20, 0.10, 0.05, 0.06, 0.04], [0.05, 0.20, 0.10, 0.04, 0.06], [0.10, 0.05, 0.20, 0.05, 0.05]]
)


def _texture(points_w: np.ndarray) -> np.ndarray:
    """(..., 3) world points -> (..., 3) uint8 RGB."""
    dirs = _TEX_DIRS / np.linalg.norm(_TEX_DIRS, axis=1, keepdims=True)
    phase = 2 * np.pi * (points_w @ dirs.T) / _TEX_WAVELENGTHS + _TEX_PHASES
    rgb = 0.5 + np.sin(phase) @ _TEX_MIX.T
    return np.clip(np.rint(255 * rgb), 0, 255).astype(np.uint8)


def render(T_w_c: np.ndarray, *, index: int = 0, timestamp: float = 0.0) -> Frame:
    """Ray-cast the room from camera pose ``T_w_c``: exact depth (metres, camera z) and
    the solid texture at each pixel centre."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    d_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d_w = d_c @ T_w_c[:3, :3].T
    o_w = T_w_c[:3, 3]
    assert np.all(o_w > ROOM_MIN) and np.all(o_w < ROOM_MAX)
    with np.errstate(divide="ignore", invalid="ignore"):
        # Inside a box the first exit along the ray is the smallest positive plane hit.
        s = np.stack([(ROOM_MIN - o_w) / d_w, (ROOM_MAX - o_w) / d_w], -1)
    s = np.where(s > 0, s, np.inf).min(axis=(-2, -1))
    depth = s.astype(np.float32)  # d_c has unit z, so the ray parameter is the camera z
    rgb = _texture(o_w + s[..., None] * d_w)
    return Frame(index=index, timestamp=timestamp, rgb=rgb, depth=depth, K=K.copy())


def _pose(rx, ry, rz, tx, ty, tz) -> np.ndarray:
    """se(3) exp of [rotation degrees (3), translation metres (3)]."""
    return se3_exp(np.r_[np.radians([rx, ry, rz]), [tx, ty, tz]])


# World poses of a short hand-held-like path: each step rotates about a different axis and
# translates, so a wrong composition order or an inverted relative motion shows.
T_W_C = [
    _pose(3.0, -5.0, 2.0, 0.10, -0.05, 0.20),
]
for step in (
    _pose(1.5, 0.5, -0.5, 0.03, -0.01, 0.02),
    _pose(-0.5, 1.8, 0.6, -0.01, 0.02, 0.03),
    _pose(0.8, -0.6, 1.5, 0.02, 0.02, -0.02),
):
    T_W_C.append(T_W_C[-1] @ step)

TOL_T = 0.002  # m
TOL_R = math.radians(0.2)


@pytest.fixture(scope="module")
def room_frames() -> list[Frame]:
    return [render(T, index=k, timestamp=100.0 + k / 30.0) for k, T in enumerate(T_W_C)]


def _blank(frame: Frame) -> Frame:
    """The same frame with no depth at all (a dropped depth image)."""
    return Frame(
        index=frame.index, timestamp=frame.timestamp, rgb=frame.rgb,
        depth=np.zeros_like(frame.depth), K=frame.K,
    )  # fmt: skip


def _assert_close(T_est: np.ndarray, T_ref: np.ndarray, tol_t=TOL_T, tol_r=TOL_R) -> None:
    dt, dr = pose_distance(T_ref, T_est)
    assert dt < tol_t and dr < tol_r, f"{dt * 1e3:.2f} mm, {math.degrees(dr):.3f} deg"


# --------------------------------------------------------------------- conventions


PAIR_FUNCTIONS = {
    "rgbd_odometry": rgbd_odometry,
    "icp": icp_point_to_plane,
    "colored_icp": colored_icp,
}


@pytest.mark.parametrize("name", sorted(PAIR_FUNCTIONS))
def test_pair_registration_returns_T_target_source(room_frames, name):
    """Open3D's result maps source points into the target frame: with source = b and
    target = a it is T_a_b = inv(T_w_a) T_w_b, not its inverse."""
    a, b = room_frames[0], room_frames[1]
    T_a_b = se3_inv(T_W_C[0]) @ T_W_C[1]
    ok, T = PAIR_FUNCTIONS[name](b, a)
    assert ok
    _assert_close(T, T_a_b)
    # The inverse is far from the answer (the test can tell the two conventions apart).
    assert pose_distance(se3_inv(T_a_b), T)[0] > 10 * TOL_T
    # Geometric meaning: b's points, mapped by T, lie on a's surfaces (depth of a at the
    # projected pixel equals the mapped point's z).
    x_b = unproject(b.depth, K)[::7, ::7].reshape(-1, 3)
    x_a = transform(T, x_b)
    uv = x_a @ K.T
    uv = np.rint(uv[:, :2] / uv[:, 2:]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    z_a = a.depth[uv[inside, 1], uv[inside, 0]]
    assert inside.mean() > 0.8
    assert np.median(np.abs(z_a - x_a[inside, 2])) < 0.01


@pytest.mark.parametrize("name", sorted(PEERS))
def test_peer_chains_T_w_c(room_frames, name):
    traj = PEERS[name](room_frames)
    assert traj.T_w_c.shape == (4, 4, 4) and traj.T_w_c.dtype == np.float64
    np.testing.assert_array_equal(traj.timestamps, [f.timestamp for f in room_frames])
    np.testing.assert_array_equal(traj.T_w_c[0], np.eye(4))
    assert traj.failures == 0
    for k in range(1, len(T_W_C)):
        # World = first camera: the estimate is T_c0_ck = inv(T_w_c0) T_w_ck.
        _assert_close(traj.T_w_c[k], se3_inv(T_W_C[0]) @ T_W_C[k], tol_t=2 * TOL_T)


@pytest.mark.parametrize("name", sorted(PEERS))
def test_failed_frame_keeps_velocity_and_next_frame_tracks_last_good(room_frames, name):
    frames = [room_frames[0], room_frames[1], _blank(room_frames[2]), room_frames[3]]
    traj = PEERS[name](frames)
    assert traj.failures == 1
    T = traj.T_w_c
    # Constant velocity: T_w_2 = T_w_1 @ (inv(T_w_0) @ T_w_1).
    np.testing.assert_allclose(T[2], T[1] @ se3_inv(T[0]) @ T[1], atol=1e-9)
    # Frame 3 registers against frame 1 (the last that tracked), not the guessed frame 2.
    _assert_close(T[3], se3_inv(T_W_C[0]) @ T_W_C[3], tol_t=2 * TOL_T)
    assert 2 not in traj.keyframes.tolist()


def test_keyframe_peer_registers_against_the_keyframe(room_frames):
    far = o3d_rgbd_hybrid_kf(room_frames, keyframe_translation=10.0, keyframe_rotation_deg=90)
    assert far.keyframes.tolist() == [0]
    near = o3d_rgbd_hybrid_kf(room_frames, keyframe_translation=1e-3, keyframe_rotation_deg=0.01)
    assert near.keyframes.tolist() == [0, 1, 2, 3]
    for traj in (far, near):
        assert traj.failures == 0
        for k in range(1, len(T_W_C)):
            _assert_close(traj.T_w_c[k], se3_inv(T_W_C[0]) @ T_W_C[k], tol_t=2 * TOL_T)


def test_step_gate_rejects_large_steps(room_frames):
    traj = o3d_rgbd_hybrid(room_frames, max_step_translation=1e-4)
    assert traj.failures == len(room_frames) - 1
    np.testing.assert_allclose(traj.T_w_c, np.broadcast_to(np.eye(4), traj.T_w_c.shape))


# ------------------------------------------------------------------ tracker (oracle)


class Oracle:
    """A registration that knows the truth: frames carry their pose in ``T_w_c``.

    ``register`` answers ``inv(T_w_target) T_w_source`` and records its calls; pairs in
    ``fail`` (source index, target index) report failure."""

    def __init__(self, fail=()):
        self.fail = set(fail)
        self.calls: list[tuple[int, int, np.ndarray]] = []

    def prepare(self, frame):
        return frame.index, frame.T_w_c

    def register(self, source, target, init):
        self.calls.append((source[0], target[0], np.array(init)))
        if (source[0], target[0]) in self.fail:
            return False, np.eye(4)
        return True, se3_inv(target[1]) @ source[1]


def _oracle_frames(n: int, seed: int = 0) -> tuple[list[Frame], np.ndarray]:
    """Frames (4x4 pixels, content unused) with large random steps (up to 40 deg, 0.4 m)
    so composition order and inversion errors are far above float noise."""
    rng = np.random.default_rng(seed)
    T = [_pose(*rng.uniform(-40, 40, 3), *rng.uniform(-1, 1, 3))]
    for _ in range(n - 1):
        T.append(T[-1] @ _pose(*rng.uniform(-40, 40, 3), *rng.uniform(-0.4, 0.4, 3)))
    frames = [
        Frame(index=k, timestamp=float(k), rgb=np.zeros((4, 4, 3), np.uint8),
              depth=np.ones((4, 4), np.float32), K=np.diag([2.0, 2.0, 1.0]), T_w_c=T[k])
        for k in range(n)
    ]  # fmt: skip
    return frames, np.stack(T)


UNGATED = dict(max_step_translation=100.0, max_step_rotation_deg=180.0)


def test_track_composes_T_w_r_times_T_r_k_and_guesses_constant_velocity():
    frames, G = _oracle_frames(6)
    oracle = Oracle()
    traj = track(frames, make_registration=lambda _intrinsic: oracle, **UNGATED)
    assert traj.failures == 0 and traj.keyframes.tolist() == list(range(6))
    expected = se3_inv(G[0]) @ G
    np.testing.assert_allclose(traj.T_w_c, expected, atol=1e-9)
    for src, tgt, init in oracle.calls:
        assert tgt == src - 1
        # Frame to frame, the guess of T_{k-1}_k is the previous step T_{k-2}_{k-1}.
        prev_step = np.eye(4) if src == 1 else se3_inv(G[src - 2]) @ G[src - 1]
        np.testing.assert_allclose(init, prev_step, atol=1e-9)


def test_track_promotes_last_tracked_frame_when_the_keyframe_fails():
    frames, G = _oracle_frames(5, seed=1)
    oracle = Oracle(fail={(3, 0), (4, 0)})
    traj = track(
        frames, make_registration=lambda _i: oracle, new_keyframe=lambda _T: False, **UNGATED
    )
    assert traj.failures == 0
    assert traj.keyframes.tolist() == [0, 2]  # frame 2 took over when (3, 0) failed
    assert [(s, t) for s, t, _ in oracle.calls] == [(1, 0), (2, 0), (3, 0), (3, 2), (4, 2)]
    np.testing.assert_allclose(traj.T_w_c, se3_inv(G[0]) @ G, atol=1e-9)
    # The guess handed to the keyframe registration is expressed in the keyframe: for
    # frame 2 against 0 it is T_0_1 @ T_0_1 (constant velocity from frame 1).
    T_0_1 = se3_inv(G[0]) @ G[1]
    np.testing.assert_allclose(oracle.calls[1][2], T_0_1 @ T_0_1, atol=1e-9)


class BasinOracle(Oracle):
    """Converges only from a guess within ``basin_deg`` of the truth."""

    def __init__(self, basin_deg: float):
        super().__init__()
        self.basin = math.radians(basin_deg)

    def register(self, source, target, init):
        ok, T = super().register(source, target, init)
        return ok and pose_distance(T, init)[1] < self.basin, T


def test_track_retries_from_rest_when_the_velocity_misleads():
    # Turn 20 deg, then back: the constant-velocity guess for frame 2 is 40 deg off, the
    # guess "still at frame 1" 20 deg, inside the 25 deg basin.
    G = np.stack([np.eye(4), _pose(0, 20, 0, 0, 0, 0), np.eye(4)])
    frames = [
        Frame(index=k, timestamp=float(k), rgb=np.zeros((4, 4, 3), np.uint8),
              depth=np.ones((4, 4), np.float32), K=np.diag([2.0, 2.0, 1.0]), T_w_c=G[k])
        for k in range(3)
    ]  # fmt: skip
    oracle = BasinOracle(25.0)
    traj = track(frames, make_registration=lambda _i: oracle, **UNGATED)
    assert traj.failures == 0
    np.testing.assert_allclose(traj.T_w_c, G, atol=1e-9)
    assert [(s, t) for s, t, _ in oracle.calls] == [(1, 0), (2, 1), (2, 1)]
    np.testing.assert_allclose(oracle.calls[2][2], np.eye(4), atol=1e-12)  # T_1_2 guess: rest


def test_track_gates_steps_and_counts_failures():
    frames, G = _oracle_frames(4, seed=2)
    traj = track(frames, make_registration=lambda _i: Oracle(), max_step_rotation_deg=1.0)
    assert traj.failures == 3  # every 1-40 deg step exceeds 1 deg
    np.testing.assert_allclose(traj.T_w_c, np.broadcast_to(np.eye(4), (4, 4, 4)))


# ------------------------------------------------------------------------ errors


def test_unknown_peer_and_options_are_errors_that_list_valid_ones(room_frames):
    with pytest.raises(BenchmarkError, match="o3d_colored_icp"):
        get_peer("orb_slam")
    with pytest.raises(BenchmarkError, match="depth_diff_max"):
        o3d_rgbd_hybrid(room_frames, depth_dif_max=0.05)
    with pytest.raises(BenchmarkError, match="depth_max"):
        RgbdOdometryConfig(depth_min=3.0, depth_max=2.0)
    with pytest.raises(BenchmarkError, match="max_iterations"):
        ColoredIcpConfig(voxel_sizes=(0.04, 0.02), max_iterations=(10,))
    with pytest.raises(BenchmarkError, match="voxel_size"):
        IcpConfig(voxel_size=0.0)
    with pytest.raises(BenchmarkError, match="no frames"):
        o3d_rgbd_hybrid([])


def test_the_registry_is_the_one_source_of_peers_and_their_configs(room_frames):
    assert set(PEERS) == set(PEER_SPECS) == {
        "o3d_rgbd_hybrid", "o3d_rgbd_hybrid_kf", "o3d_icp_point_to_plane", "o3d_colored_icp"}
    named = {"o3d_rgbd_hybrid": o3d_rgbd_hybrid, "o3d_rgbd_hybrid_kf": o3d_rgbd_hybrid_kf,
             "o3d_icp_point_to_plane": o3d_icp_point_to_plane,
             "o3d_colored_icp": o3d_colored_icp}
    for name, fn in named.items():
        assert PEERS[name] is fn and get_peer(name) is fn and fn.__name__ == name
        assert PEER_SPECS[name].config.__name__ in fn.__doc__
    assert PEER_SPECS["o3d_rgbd_hybrid_kf"].config is RgbdKeyframeConfig
    # A config of another peer's class is an error naming the expected class.
    with pytest.raises(BenchmarkError, match="o3d_icp_point_to_plane: config must be a IcpConfig"):
        o3d_icp_point_to_plane(room_frames, config=RgbdOdometryConfig())
    with pytest.raises(BenchmarkError, match="config must be a ColoredIcpConfig"):
        colored_icp(room_frames[1], room_frames[0], config=IcpConfig())
    with pytest.raises(BenchmarkError, match="unknown peer 'icp'; valid: "):
        track_peer("icp", room_frames)
    # The generic runner with a config object equals the named function with options.
    a = track_peer("o3d_rgbd_hybrid", room_frames[:3],
                   config=RgbdOdometryConfig(iterations=(10, 5, 3)))
    b = o3d_rgbd_hybrid(room_frames[:3], iterations=(10, 5, 3))
    np.testing.assert_allclose(a.T_w_c, b.T_w_c, atol=1e-6)  # Open3D sums in threads


def test_keyframe_rule_of_the_configs():
    kf = RgbdKeyframeConfig(keyframe_translation=0.05, keyframe_rotation_deg=5.0)
    assert not kf.new_keyframe(_pose(0, 0, 0, 0.04, 0, 0))
    assert kf.new_keyframe(_pose(0, 0, 0, 0.0, 0.06, 0))
    assert not kf.new_keyframe(_pose(0, 4.9, 0, 0, 0, 0))
    assert kf.new_keyframe(_pose(5.1, 0, 0, 0, 0, 0))
    # The frame-to-frame peers take every tracked frame as the next reference.
    assert RgbdOdometryConfig().new_keyframe(np.eye(4))
    assert IcpConfig().new_keyframe(np.eye(4)) and ColoredIcpConfig().new_keyframe(np.eye(4))


def test_frames_of_different_size_are_an_error(room_frames):
    small = Frame(index=1, timestamp=1.0, rgb=room_frames[1].rgb[::2, ::2].copy(),
                  depth=room_frames[1].depth[::2, ::2].copy(), K=K)  # fmt: skip
    with pytest.raises(BenchmarkError, match="differs from the first"):
        o3d_rgbd_hybrid([room_frames[0], small])


# ------------------------------------------------------------------------ run_peer


def test_run_peer_times_tracking_without_frame_io(room_frames):
    delay = 0.1

    def slow_frames():
        for f in room_frames[:3]:
            time.sleep(delay)
            yield f

    start = time.perf_counter()
    result = run_peer("o3d_icp_point_to_plane", slow_frames(), voxel_size=0.03)
    wall = time.perf_counter() - start
    assert result.n_frames == 3 and result.failures == 0
    assert result.io_seconds >= 3 * delay
    assert result.seconds + result.io_seconds <= wall + 1e-6
    assert result.fps == pytest.approx(3 / result.seconds)
    assert result.peak_memory_mb > 10.0
    assert result.options == {"voxel_size": 0.03}
    assert result.summary()["n_keyframes"] == 3


# ------------------------------------------------------------------------ real data


N_REAL = 30


@pytest.fixture(scope="module")
def rpy_frames(rpy_dir):
    from datasets.tum import TumSequence

    seq = TumSequence(rpy_dir, max_frames=N_REAL, resize=(320, 240))
    return list(seq), seq.groundtruth


@pytest.mark.parametrize(
    "name",
    [pytest.param(n, marks=pytest.mark.slow) if n == "o3d_colored_icp" else n for n in PEERS],
)
def test_peer_on_real_fr1_rpy(rpy_frames, name):
    from slam.evaluation import evaluate

    frames, (gt_t, gt_T) = rpy_frames
    traj = PEERS[name](frames)
    assert traj.T_w_c.shape == (N_REAL, 4, 4) and np.all(np.isfinite(traj.T_w_c))
    assert traj.failures <= 2
    m = evaluate(traj.timestamps, traj.T_w_c, gt_t, gt_T)
    # Observed (320x240, 30 frames): ATE 0.016-0.025 m, RPE 5-7 mm and 0.5-0.85 deg per
    # frame (RGB-D SLAM's published trajectory scores 0.012 m, 6.2 mm, 0.49 deg on these
    # frames: per-frame RPE here is dominated by the ground truth's own noise).
    assert m.ate_rmse < 0.04, m.to_dict()
    assert m.rpe_trans_rmse < 0.012 and m.rpe_rot_rmse < 1.2, m.to_dict()
    # The camera turns 63 deg in this second; standing still would miss all of it.
    T_gt_0_n = se3_inv(gt_pose(gt_t, gt_T, traj.timestamps[0])) @ gt_pose(
        gt_t, gt_T, traj.timestamps[-1]
    )
    _, gt_angle = pose_distance(np.eye(4), T_gt_0_n)
    _, err_angle = pose_distance(T_gt_0_n, se3_inv(traj.T_w_c[0]) @ traj.T_w_c[-1])
    assert gt_angle > math.radians(50) and err_angle < 0.15 * gt_angle


def gt_pose(gt_t: np.ndarray, gt_T: np.ndarray, t: float) -> np.ndarray:
    """Ground-truth pose nearest in time (mocap at 100 Hz: within 5 ms)."""
    k = int(np.argmin(np.abs(gt_t - t)))
    assert abs(gt_t[k] - t) < 0.01
    return gt_T[k]


def test_cli_writes_trajectory_and_prints_metrics(rpy_dir, tmp_path, capsys):
    from datasets.tum import read_trajectory

    out = tmp_path / "traj.txt"
    report = tmp_path / "r.json"
    argv = [str(rpy_dir), "--peer", "o3d_rgbd_hybrid", "--out", str(out), "--max-frames", "6",
            "--resolution", "160x120", "--json", str(report)]  # fmt: skip
    assert main(argv) == 0
    t, T = read_trajectory(out)
    assert t.shape == (6,) and T.shape == (6, 4, 4)
    printed = capsys.readouterr().out
    assert "ATE RMSE" in printed and "160x120" in printed
    summary = json.loads(report.read_text())
    assert summary["n_frames"] == 6 and summary["metrics"]["ate_rmse"] < 0.05


def test_cli_reports_project_errors_in_one_line(tmp_path, capsys):
    rc = main([str(tmp_path / "missing"), "--peer", "o3d_rgbd_hybrid", "--out", "x.txt"])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:")
