"""TUM RGB-D sequences as ROS 1 bags (``rgbd_dataset_freiburg1_rpy.bag``), read like folders.

TUM publishes every sequence both as a folder (``rgb.txt``, ``depth.txt``, PNGs) and as a
ROS 1 bag with the topics

    /camera/rgb/image_color     sensor_msgs/Image, rgb8, 640x480
    /camera/depth/image         sensor_msgs/Image, 32FC1, metres (NaN = missing)
    /camera/rgb/camera_info     sensor_msgs/CameraInfo (also /camera/depth/camera_info)
    /tf                         the motion-capture pose of the Kinect (and fixed frames)

``BagSequence`` reads such a bag with the pure-Python ``rosbags`` package (no ROS install)
and yields the same ``datasets.Frame`` objects as ``datasets.tum.TumSequence`` on the
folder of the same sequence:

- Time stamps are the images' ``header.stamp`` written as TUM's lists write them, with 6
  decimals (``float("%.6f" % t)``), so a bag and its folder give identical stamps; rgb and
  depth are associated by ``datasets.tum.associate`` (within 0.02 s), frames are selected
  by ``[first_frame::stride][:max_frames]`` of the associated pairs, and ground truth is
  interpolated at the rgb stamps, all exactly as ``TumSequence`` does.
- Images go through the same ``datasets.tum.ImageReader`` (undistortion, resize): rgb8 /
  bgr8 / rgba8 / bgra8 / mono8 colour; depth 32FC1 in metres (NaN and inf become 0,
  missing) or 16UC1 in millimetres (REP 118).
- Camera, in precedence order: ``intrinsics`` (a ``CameraIntrinsics`` or an override file),
  the calibration TUM publishes for the Kinect the file name names (``freiburg1`` ...: the
  one the folder reader uses), the bag's ``camera_info`` topic, TUM's default.
- Ground truth, in precedence order: ``groundtruth`` (a TUM trajectory file), the file
  TUM publishes beside the bag (``<name>-groundtruth.txt``) or a ``groundtruth.txt`` in
  the bag's folder, else the ``/tf`` topic: the chain of transforms from the tf tree's
  root (the motion-capture world) to the rgb images' ``frame_id``, which must hold exactly
  one moving transform. Without any of these frames have no ground truth.

Messages are located once when the bag is opened (one pass over the image and tf topics);
a frame's images are read from the bag when the frame is asked for and never cached.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from datasets.camera import (
    _FREIBURG_RE,
    TUM_DEFAULT_INTRINSICS,
    CameraIntrinsics,
    intrinsics_for_sequence,
    load_intrinsics,
)
from datasets.errors import (
    AssociationError,
    CalibrationError,
    DatasetError,
    DatasetFileNotFoundError,
    ImageError,
)
from datasets.frame import Frame
from datasets.tum import (
    MAX_DIFFERENCE,
    ImageReader,
    TimedFrames,
    associate,
    check_frame_index,
    check_selection,
    read_trajectory,
    select_frames,
)

logger = logging.getLogger(__name__)

BAG_SUFFIX = ".bag"
RGB_TOPIC = "/camera/rgb/image_color"
DEPTH_TOPIC = "/camera/depth/image"
CAMERA_INFO_TOPIC = "/camera/rgb/camera_info"
TF_TOPIC = "/tf"
GROUNDTRUTH_SUFFIX = "-groundtruth.txt"  # TUM's name of the file published beside the bag

#: Colour encodings read, with the name of OpenCV's conversion to BGR (None: already BGR).
_COLOUR = {"rgb8": "COLOR_RGB2BGR", "bgr8": None, "rgba8": "COLOR_RGBA2BGR",
           "bgra8": "COLOR_BGRA2BGR", "mono8": "COLOR_GRAY2BGR"}
#: Depth encodings read: numpy dtype and raw units per metre.
_DEPTH = {"32FC1": (np.float32, 1.0), "16UC1": (np.uint16, 1000.0)}
_STATIC_TOL = 1e-9  # max entry difference of a transform that counts as fixed


def _stamp(header) -> float:
    """``header.stamp`` in seconds as TUM's lists write it (6 decimals)."""
    return float("%.6f" % (int(header.stamp.sec) + int(header.stamp.nanosec) * 1e-9))


def _frame_id(name: str) -> str:
    return str(name).lstrip("/")  # tf (ROS 1) names may start with '/', tf2 names do not


def _transform_matrix(transform) -> np.ndarray:
    T = np.eye(4)
    q = transform.rotation
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    t = transform.translation
    T[:3, 3] = (t.x, t.y, t.z)
    return T


class _Topic:
    """One topic of the bag and a typestore built from the bag's own message definition
    (old bags, e.g. TUM's from 2011, carry older definitions than today's ROS has).

    Holds names and text only (the typestore is rebuilt on demand), so it pickles.
    """

    def __init__(self, path: Path, connection):
        self.path = path
        self.topic = connection.topic
        self.msgtype = connection.msgtype
        self.msgdef = connection.msgdef.data
        self._store = None

    def connections(self, reader) -> list:
        return [c for c in reader.connections if c.topic == self.topic]

    def _typestore(self):
        if self._store is None:
            from rosbags.typesys import Stores, get_types_from_msg, get_typestore

            store = get_typestore(Stores.EMPTY)
            try:
                store.register(get_types_from_msg(self.msgdef, self.msgtype))
            except Exception as exc:  # rosbags raises several types on a broken definition
                raise DatasetError(
                    f"{self.path}: topic {self.topic}: cannot parse its message definition "
                    f"({self.msgtype}): {exc}"
                ) from None
            self._store = store
        return self._store

    def decode(self, raw: bytes):
        store = self._typestore()
        try:
            return store.deserialize_ros1(raw, self.msgtype)
        except Exception as exc:
            raise DatasetError(
                f"{self.path}: topic {self.topic}: cannot decode a {self.msgtype} message: {exc}"
            ) from None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_store": None}


def _image_array(path: Path, topic: str, msg, table: dict) -> tuple[np.ndarray, str]:
    """(H, W[, C]) array of a sensor_msgs/Image in its own encoding (row padding removed)."""
    encoding = str(msg.encoding)
    if encoding not in table:
        raise ImageError(
            f"{path}: topic {topic}: image encoding {encoding!r} is not read here; "
            f"supported: {', '.join(table)}"
        )
    if encoding in _DEPTH:
        dtype, channels = np.dtype(_DEPTH[encoding][0]), 1
    else:
        dtype, channels = np.dtype(np.uint8), 1 if encoding == "mono8" else len(encoding) - 1
    if int(msg.is_bigendian) and dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < row or data.size < h * step:
        raise ImageError(
            f"{path}: topic {topic}: {w}x{h} {encoding} image needs {h} rows of {row} bytes, "
            f"got step {step} and {data.size} bytes"
        )
    rows = data[: h * step].reshape(h, step)[:, :row]
    image = np.ascontiguousarray(rows).view(dtype).reshape((h, w) if channels == 1 else
                                                          (h, w, channels))
    return image.astype(dtype.newbyteorder("=")), encoding


def _camera_from_info(path: Path, msg) -> CameraIntrinsics:
    """Intrinsics of a sensor_msgs/CameraInfo (``K`` row-major; plumb_bob ``D``)."""
    K = np.asarray(msg.K, dtype=np.float64).reshape(-1)
    D = np.asarray(msg.D, dtype=np.float64).reshape(-1)
    model = str(getattr(msg, "distortion_model", "") or "plumb_bob")
    if K.size != 9 or K[0] <= 0.0:
        raise CalibrationError(f"{path}: camera_info has no usable K: {K.tolist()}")
    if model not in ("plumb_bob", "rational_polynomial") or (
            D.size > 5 and np.any(D[5:] != 0.0)):
        raise CalibrationError(
            f"{path}: camera_info distortion model {model!r} with D={D.tolist()} is not the "
            "5-coefficient plumb_bob model; give the camera with intrinsics= (--intrinsics)"
        )
    dist = tuple(np.pad(D[:5], (0, 5 - min(D.size, 5))).tolist())
    return CameraIntrinsics(K[0], K[4], K[2], K[5], width=int(msg.width),
                            height=int(msg.height), dist=dist)


class BagSequence(TimedFrames):
    """Lazy reader of a TUM RGB-D ROS 1 bag, with ``TumSequence``'s interface and frames.

    Args:
        path: the ``.bag`` file.
        intrinsics, undistort, resize, max_frames, stride, first_frame, offset,
            max_difference, gt_max_gap: as ``datasets.tum.TumSequence``.
        groundtruth: a TUM trajectory file; default: see the module docstring.
        rgb_topic, depth_topic, camera_info_topic, tf_topic: topic names (TUM's by default).

    Raises:
        DatasetFileNotFoundError: no such file. DatasetError: not a readable ROS 1 bag, a
            topic is missing (the message lists the bag's topics and types), an image
            encoding or size is not supported, no rgb/depth pairs associate.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        intrinsics: CameraIntrinsics | str | Path | None = None,
        undistort: bool = False,
        resize: tuple[int, int] | None = None,
        max_frames: int | None = None,
        stride: int = 1,
        first_frame: int = 0,
        offset: float = 0.0,
        max_difference: float = MAX_DIFFERENCE,
        gt_max_gap: float = 0.1,
        groundtruth: str | Path | None = None,
        rgb_topic: str = RGB_TOPIC,
        depth_topic: str = DEPTH_TOPIC,
        camera_info_topic: str = CAMERA_INFO_TOPIC,
        tf_topic: str = TF_TOPIC,
    ):
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetFileNotFoundError(f"ROS bag not found: {self.path}")
        check_selection(first_frame=first_frame, stride=stride, max_frames=max_frames)
        if not (np.isfinite(max_difference) and max_difference > 0.0):
            raise DatasetError(f"max_difference must be a positive number, got {max_difference}")
        self._lock = threading.Lock()
        self._reader = None
        reader = self._open()
        topics = {c.topic: c for c in reader.connections}
        self._rgb = self._topic(topics, rgb_topic)
        self._depth = self._topic(topics, depth_topic)

        rgb_t, rgb_keys, rgb_frame_id, rgb_size = self._index(reader, self._rgb)
        depth_t, depth_keys, _, depth_size = self._index(reader, self._depth)
        if rgb_size != depth_size:
            raise ImageError(f"{self.path}: rgb images are {rgb_size[0]}x{rgb_size[1]} but depth "
                             f"images {depth_size[0]}x{depth_size[1]}; they must match")

        raw_camera, camera_source = self._camera(intrinsics, topics.get(camera_info_topic))
        if raw_camera.width_height != rgb_size:
            raise ImageError(
                f"{self.path}: images are {rgb_size[0]}x{rgb_size[1]}, the camera (from "
                f"{camera_source}) expects {raw_camera.width}x{raw_camera.height}"
            )
        self.raw_camera: CameraIntrinsics = raw_camera
        self._images: dict[str, ImageReader] = {}
        self._undistort, self._resize = bool(undistort), resize
        self.camera: CameraIntrinsics = self._image_reader(next(iter(_DEPTH))).camera
        self.undistort = self._undistort

        i, j = associate(rgb_t, depth_t, offset=offset, max_difference=max_difference)
        if i.size == 0:
            raise AssociationError(
                f"{self.path}: no rgb/depth pairs within {max_difference} s (offset {offset} s): "
                f"{rgb_topic} spans [{rgb_t[0]:.6f}, {rgb_t[-1]:.6f}] ({rgb_t.size} images), "
                f"{depth_topic} spans [{depth_t[0]:.6f}, {depth_t[-1]:.6f}] ({depth_t.size})"
            )
        keep = select_frames(i.size, first_frame=first_frame, stride=stride,
                             max_frames=max_frames, what=f"{self.path} (associated pairs)")
        i, j = i[keep], j[keep]
        self._rgb_t, self._depth_t = rgb_t[i], depth_t[j]
        self._rgb_keys = [rgb_keys[k] for k in i.tolist()]
        self._depth_keys = [depth_keys[k] for k in j.tolist()]
        self._rgb_t.setflags(write=False)
        self._depth_t.setflags(write=False)

        gt, gt_source = self._groundtruth(reader, groundtruth, topics.get(tf_topic), rgb_frame_id)
        if gt is not None:
            ok = self._set_groundtruth(gt[0], gt[1], gt_max_gap)
            if not ok.any():
                logger.warning("%s: the ground truth from %s does not cover any frame "
                               "(its poses span [%.6f, %.6f] s, the frames [%.6f, %.6f] s)",
                               self.path, gt_source, gt[0][0], gt[0][-1], self._rgb_t[0],
                               self._rgb_t[-1])
        logger.info(
            "%s: %d frames (of %d rgb, %d depth), camera from %s, ground truth: %s",
            self.name, len(self), rgb_t.size, depth_t.size, camera_source, gt_source or "no",
        )

    # -- opening and indexing

    def _open(self):
        if self._reader is not None:
            return self._reader
        try:
            from rosbags.rosbag1 import Reader
        except ImportError:
            raise DatasetError(
                f"{self.path}: reading ROS bags needs the rosbags package "
                "(pip install 'rosbags>=0.11,<0.12')"
            ) from None
        reader = Reader(self.path)
        try:
            reader.open()
        except Exception as exc:  # ReaderError and struct/decompression errors alike
            raise DatasetError(f"{self.path}: not a readable ROS 1 bag: {exc}") from None
        self._reader = reader
        return reader

    def _topic(self, topics: dict, name: str) -> _Topic:
        if name not in topics:
            have = ", ".join(f"{t} ({c.msgtype})" for t, c in sorted(topics.items())) or "none"
            raise DatasetError(f"{self.path}: no topic {name}; the bag has: {have}")
        conn = topics[name]
        if conn.msgtype != "sensor_msgs/msg/Image":
            raise DatasetError(f"{self.path}: topic {name} holds {conn.msgtype}, expected "
                               "sensor_msgs/Image")
        return _Topic(self.path, conn)

    def _index(self, reader, topic: _Topic):
        """Header stamps (s, 6 decimals, sorted), message keys (bag time ns, ordinal among
        that topic's messages at that time), the first frame_id and (width, height)."""
        stamps, keys, size, frame_id = [], [], None, ""
        last_time, ordinal = None, 0
        for _, t_ns, raw in reader.messages(connections=topic.connections(reader)):
            msg = topic.decode(raw)
            ordinal = ordinal + 1 if t_ns == last_time else 0
            last_time = t_ns
            stamps.append(_stamp(msg.header) if msg.header.stamp.sec else float(
                "%.6f" % (t_ns * 1e-9)))
            keys.append((int(t_ns), ordinal))
            wh = (int(msg.width), int(msg.height))
            if size is None:
                size, frame_id = wh, _frame_id(msg.header.frame_id)
            elif wh != size:
                raise ImageError(f"{self.path}: topic {topic.topic}: image at "
                                 f"{stamps[-1]:.6f} s is {wh[0]}x{wh[1]}, earlier ones "
                                 f"{size[0]}x{size[1]}")
        name = topic.topic
        if not stamps:
            raise DatasetError(f"{self.path}: topic {name} has no messages")
        t = np.asarray(stamps, dtype=np.float64)
        order = np.argsort(t, kind="stable")
        t = t[order]
        dup = np.flatnonzero(np.diff(t) <= 0.0)
        if dup.size:
            raise DatasetError(f"{self.path}: topic {name}: two images have the stamp "
                               f"{t[dup[0]]:.6f} s; stamps must be distinct")
        return t, [keys[k] for k in order.tolist()], frame_id, size

    def _camera(self, intrinsics, info_conn) -> tuple[CameraIntrinsics, str]:
        if isinstance(intrinsics, CameraIntrinsics):
            return intrinsics, "argument"
        if intrinsics is not None:
            return load_intrinsics(intrinsics), str(intrinsics)
        if _FREIBURG_RE.search(self.name) is not None:  # checked first: no warning otherwise
            return intrinsics_for_sequence(self.name)[0], "file name (TUM calibration)"
        if info_conn is not None:
            topic = _Topic(self.path, info_conn)
            reader = self._open()
            for _, _, raw in reader.messages(connections=topic.connections(reader)):
                return _camera_from_info(self.path, topic.decode(raw)), topic.topic
        logger.warning("%s: no camera_info topic and the name names no Freiburg camera; "
                       "using TUM's default intrinsics fx=fy=525 cx=319.5 cy=239.5", self.path)
        return TUM_DEFAULT_INTRINSICS, "TUM default"

    def _groundtruth(self, reader, groundtruth, tf_conn, camera_frame: str):
        if groundtruth is not None:
            return read_trajectory(groundtruth, duplicates="keep_last"), str(groundtruth)
        for candidate in (self.path.with_name(self.name + GROUNDTRUTH_SUFFIX),
                          self.path.with_name("groundtruth.txt")):
            if candidate.is_file():
                gt = read_trajectory(candidate, duplicates="keep_last")
                if gt[0].size >= 2:
                    return gt, str(candidate)
                logger.warning("%s: %d pose(s); at least 2 are needed", candidate, gt[0].size)
        if tf_conn is None:
            return None, None
        gt = _tf_chain(self.path, reader, _Topic(self.path, tf_conn), camera_frame)
        return (gt, f"{tf_conn.topic} ({camera_frame})") if gt is not None else (None, None)

    def _image_reader(self, encoding: str) -> ImageReader:
        """The converter of one depth encoding (its raw units per metre)."""
        if encoding not in self._images:
            raw = dataclasses.replace(self.raw_camera, depth_scale=_DEPTH[encoding][1])
            self._images[encoding] = ImageReader(raw, undistort=self._undistort,
                                                 resize=self._resize)
        return self._images[encoding]

    def _message(self, topic: _Topic, key: tuple[int, int]):
        t_ns, ordinal = key
        with self._lock:
            reader = self._open()
            found = [raw for _, _, raw in reader.messages(
                connections=topic.connections(reader), start=t_ns, stop=t_ns + 1)]
        if ordinal >= len(found):
            raise DatasetError(f"{self.path}: message of {topic.topic} at bag time "
                               f"{t_ns} ns is gone (was the bag changed while open?)")
        return topic.decode(found[ordinal])

    def close(self) -> None:
        """Close the bag file (reopened when another frame is read)."""
        with self._lock:
            if self._reader is not None:
                self._reader.close()
                self._reader = None

    def __enter__(self) -> BagSequence:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_reader"], state["_lock"] = None, None  # an open file and a lock do not pickle
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    # -- metadata

    @property
    def name(self) -> str:
        """The bag's file name without ``.bag`` (e.g. ``rgbd_dataset_freiburg1_rpy``)."""
        return self.path.name[: -len(BAG_SUFFIX)] if self.path.name.lower().endswith(
            BAG_SUFFIX) else self.path.name

    def __len__(self) -> int:
        return len(self._rgb_keys)

    def __repr__(self) -> str:
        return f"BagSequence({str(self.path)!r}, frames={len(self)}, camera={self.camera})"

    # -- frames

    def __getitem__(self, index: int) -> Frame:
        import cv2

        k = check_frame_index(index, len(self))
        rgb_msg = self._message(self._rgb, self._rgb_keys[k])
        depth_msg = self._message(self._depth, self._depth_keys[k])
        colour, encoding = _image_array(self.path, self._rgb.topic, rgb_msg, _COLOUR)
        code = _COLOUR[encoding]
        bgr = colour if code is None else cv2.cvtColor(colour, getattr(cv2, code))
        depth, depth_encoding = _image_array(self.path, self._depth.topic,
                                             depth_msg, _DEPTH)
        if depth.dtype.kind == "f":
            depth = np.where(np.isfinite(depth) & (depth > 0.0), depth, np.float32(0.0))
        rgb, depth, valid_fraction = self._image_reader(depth_encoding).convert(bgr, depth)
        if valid_fraction == 0.0:
            logger.warning("%s frame %d: depth image has no valid pixel", self.name, k)
        return self._frame(k, rgb, depth, valid_fraction, str(self.path), str(self.path))


def _tf_chain(path: Path, reader, topic: _Topic, camera_frame: str):
    """Poses of ``camera_frame`` in the tf tree's root frame from a tf topic, or None.

    Every edge on the path from the root to ``camera_frame`` but one must be fixed; the
    moving one (the motion-capture pose) gives the time stamps, the others are composed
    with it: ``T_root_cam = T_root_a ... T_b_cam``.
    """
    edges: dict[tuple[str, str], list[tuple[float, np.ndarray]]] = {}
    for _, _, raw in reader.messages(connections=topic.connections(reader)):
        for tr in topic.decode(raw).transforms:
            key = (_frame_id(tr.header.frame_id), _frame_id(tr.child_frame_id))
            t = int(tr.header.stamp.sec) + int(tr.header.stamp.nanosec) * 1e-9
            edges.setdefault(key, []).append((t, _transform_matrix(tr.transform)))
    parent = {child: par for par, child in edges}
    if camera_frame not in parent:
        logger.warning("%s: %s has no transform to the images' frame %r; no ground truth",
                       path, topic.topic, camera_frame)
        return None
    chain, frame = [], camera_frame
    while frame in parent and len(chain) <= len(parent):
        chain.append((parent[frame], frame))
        frame = parent[frame]
    chain.reverse()  # root first
    moving = [e for e in chain if len(edges[e]) > 1 and any(
        np.abs(T - edges[e][0][1]).max() > _STATIC_TOL for _, T in edges[e])]
    if len(moving) != 1:
        logger.warning("%s: %s: %d moving transforms between %r and %r (expected 1); no "
                       "ground truth", path, topic.topic, len(moving), chain[0][0],
                       camera_frame)
        return None
    samples = sorted(edges[moving[0]], key=lambda s: s[0])
    t = np.array([s[0] for s in samples])
    keep = np.append(np.diff(t) > 0.0, True)  # repeated stamps: keep the last pose
    t = t[keep]
    T = np.stack([s[1] for s in samples])[keep]
    before, after = np.eye(4), np.eye(4)
    seen_moving = False
    for e in chain:
        if e == moving[0]:
            seen_moving = True
        elif seen_moving:
            after = after @ edges[e][-1][1]
        else:
            before = before @ edges[e][-1][1]
    return t, before @ T @ after
