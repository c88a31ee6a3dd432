"""TUM trajectory files: round trips, an independent reader (evo), validation, writer."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datasets.errors import DatasetError, ParseError, TimestampError
from datasets.tum import TrajectoryWriter, read_trajectory, write_trajectory


def random_poses(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = 1305031229.5 + np.cumsum(rng.uniform(0.01, 0.05, n))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = rng.uniform(-5.0, 5.0, (n, 3))
    return t, T


def test_round_trip(tmp_path):
    t, T = random_poses(50)
    path = tmp_path / "sub" / "traj.txt"
    write_trajectory(path, t, T)
    t2, T2 = read_trajectory(path)
    np.testing.assert_allclose(t2, t, atol=5e-7, rtol=0)  # %.6f time
    np.testing.assert_allclose(T2, T, atol=5e-8, rtol=0)  # 9 significant digits
    assert T2.dtype == np.float64 and T2.shape == (50, 4, 4)


def test_file_format_is_t_txyz_qxyzw(tmp_path):
    # A 90 degree turn about z at (1, 2, 3): q = (0, 0, sin 45, cos 45), scalar last.
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [1.0, 2.0, 3.0]
    path = tmp_path / "one.txt"
    write_trajectory(path, [12.5], T[None])
    lines = path.read_text().splitlines()
    assert lines[0].startswith("#")
    fields = lines[1].split(" ")
    assert fields[0] == "12.500000"
    np.testing.assert_allclose(
        [float(x) for x in fields[1:]], [1, 2, 3, 0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-9
    )


def test_evo_reads_what_we_write(tmp_path):
    """evo's own TUM reader (wxyz in memory) agrees with our poses."""
    file_interface = pytest.importorskip("evo.tools.file_interface")
    t, T = random_poses(20, seed=3)
    path = tmp_path / "traj.txt"
    write_trajectory(path, t, T)
    traj = file_interface.read_tum_trajectory_file(str(path))
    np.testing.assert_allclose(traj.timestamps, t, atol=5e-7, rtol=0)
    np.testing.assert_allclose(np.asarray(traj.poses_se3), T, atol=5e-8, rtol=0)


def test_reads_tum_groundtruth_like_numpy(data_root):
    path = data_root / "tum" / "groundtruth" / "rgbd_dataset_freiburg1_rpy-groundtruth.txt"
    t, T = read_trajectory(path)
    raw = np.loadtxt(path, comments="#")
    np.testing.assert_array_equal(t, raw[:, 0])
    np.testing.assert_array_equal(T[:, :3, 3], raw[:, 1:4])
    q = raw[:, 4:] / np.linalg.norm(raw[:, 4:], axis=1, keepdims=True)
    np.testing.assert_allclose(T[:, :3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)


def test_reader_normalises_quaternions_and_accepts_separators(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text(
        "# c\n\n1.0,0\t0 0   0 0 0 2.0\n 2.0 1 1 1 0 0 0 -3\n3 0 0 0 0 0 1e308 1e308\n"
    )
    t, T = read_trajectory(path)
    np.testing.assert_array_equal(t, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-15)
    np.testing.assert_allclose(T[1, :3, :3], np.eye(3), atol=1e-15)
    # Components whose squares overflow still normalise: 90 degrees about z.
    np.testing.assert_allclose(T[2, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_empty_file_is_an_empty_trajectory(tmp_path):
    path = tmp_path / "t.txt"
    write_trajectory(path, np.zeros(0), np.zeros((0, 4, 4)))
    t, T = read_trajectory(path)
    assert t.shape == (0,) and T.shape == (0, 4, 4)


@pytest.mark.parametrize(
    ("body", "error", "line_no", "snippet"),
    [
        ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n", ParseError, 2, "8 numbers"),
        ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1 9\n", ParseError, 2, "8 numbers"),
        ("1 0 0 0 0 0 0 1\n2 0 x 0 0 0 0 1\n", ParseError, 2, "'x'"),
        ("1 0 0 0 0 0 0 1\n2 0 nan 0 0 0 0 1\n", ParseError, 2, "finite"),
        ("1 0 0 0 0 0 0 1\n2 0 inf 0 0 0 0 1\n", ParseError, 2, "finite"),
        ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1e-9\n", ParseError, 2, "quaternion"),
        ("# h\n2 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", TimestampError, 3, "earlier"),
        ("# h\n2 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n", TimestampError, 3, "duplicate"),
    ],
)
def test_reader_rejects_bad_lines(tmp_path, body, error, line_no, snippet):
    path = tmp_path / "bad.txt"
    path.write_text(body)
    with pytest.raises(error) as info:
        read_trajectory(path)
    message = str(info.value)
    assert str(path) in message and f"line {line_no}" in message and snippet in message


def test_reader_missing_and_undecodable(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        read_trajectory(tmp_path / "none.txt")
    path = tmp_path / "bin.txt"
    path.write_bytes(b"1 0 0 0 0 0 0 1\n\xff\xfe\n")
    with pytest.raises(ParseError, match="line 2"):
        read_trajectory(path)


def test_writer_rejects_bad_poses_and_keeps_old_file(tmp_path):
    t, T = random_poses(3)
    path = tmp_path / "traj.txt"
    write_trajectory(path, t, T)
    before = path.read_bytes()
    bad = T.copy()
    bad[1, :3, :3] *= 1.01
    with pytest.raises(DatasetError, match="rigid"):
        write_trajectory(path, t, bad)
    with pytest.raises(TimestampError):
        write_trajectory(path, t[::-1], T)
    with pytest.raises(TimestampError):  # distinct floats, equal at 6 decimals
        write_trajectory(path, [1.0, 1.0 + 1e-8], T[:2])
    with pytest.raises(DatasetError, match="shape|expected"):
        write_trajectory(path, t, T[:2])
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["traj.txt"]  # no temp files left


def test_trajectory_writer_is_valid_at_all_times(tmp_path):
    t, T = random_poses(6, seed=1)
    path = tmp_path / "est.txt"
    with TrajectoryWriter(path) as writer:
        assert read_trajectory(path)[0].shape == (0,)
        for k in range(4):
            writer.append(t[k], T[k])
            t_read, T_read = read_trajectory(path)  # without flush() or close()
            assert t_read.shape == (k + 1,)
            np.testing.assert_allclose(T_read, T[: k + 1], atol=5e-8)
        with pytest.raises(TimestampError):
            writer.append(t[2], T[2])
        assert writer.count == 4

        # A loop closure moves every pose: rewrite atomically, then keep appending.
        T_shifted = T.copy()
        T_shifted[:, :3, 3] += 1.0
        writer.rewrite(t[:4], T_shifted[:4])
        np.testing.assert_allclose(read_trajectory(path)[1], T_shifted[:4], atol=5e-8)
        writer.append(t[4], T_shifted[4])
        writer.flush()
        t_read, T_read = read_trajectory(path)
        np.testing.assert_allclose(t_read, t[:5], atol=5e-7)
        np.testing.assert_allclose(T_read, T_shifted[:5], atol=5e-8)
        with pytest.raises(TimestampError):
            writer.append(t[3], T[3])
    with pytest.raises(DatasetError, match="closed"):
        writer.append(t[5], T[5])
    assert read_trajectory(path)[0].shape == (5,)


def test_repeated_stamps_keep_last_like_tum_tools(tmp_path):
    from datasets.errors import TimestampError
    from datasets.tum import read_trajectory

    path = tmp_path / "gt.txt"
    path.write_text("1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n2.0 5 0 0 0 0 0 1\n3.0 2 0 0 0 0 0 1\n")
    with pytest.raises(TimestampError, match="line 3"):
        read_trajectory(path)
    t, T = read_trajectory(path, duplicates="keep_last")
    assert t.tolist() == [1.0, 2.0, 3.0]
    assert T[1, 0, 3] == 5.0  # the last of the repeated stamp
