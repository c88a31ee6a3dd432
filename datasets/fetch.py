"""Download TUM RGB-D sequences and 7-Scenes scenes from their official sources.

    trust3r-fetch list
    trust3r-fetch tum fr1_rpy [fr1_xyz ...] [--bag] [--dest DIR]
    trust3r-fetch 7scenes redkitchen [--seq 1,2] [--dest DIR]

(the command line is ``trust3r_cli.main_fetch``; ``python -m datasets.fetch`` is the same
command.)

Layout under DEST (``--dest``, default ``$TRUST3R_DATA``, else ``./data``), what the readers
(``datasets.open_sequence``) open:

    DEST/tum/rgbd_dataset_freiburg1_rpy/           the TUM folder (rgb.txt, depth.txt, ...)
    DEST/tum/rgbd_dataset_freiburg1_rpy.bag        with --bag: the ROS 1 bag, and beside it
    DEST/tum/rgbd_dataset_freiburg1_rpy-groundtruth.txt
    DEST/7scenes/redkitchen/seq-01/                frame-NNNNNN.color.png/.depth.png/.pose.txt

Sources: TUM's ``https://cvg.cit.tum.de/rgbd/dataset/freiburgN/<name>.tgz`` (``.bag``,
``-groundtruth.txt``) and Microsoft's ``https://download.microsoft.com/download/2/8/5/
28564B23-0828-408F-8631-23B1EFF1DAC8/<scene>.zip`` (each holds one ``seq-XX.zip`` per
sequence). ``--base-url`` replaces the part before ``freiburgN/...`` or ``<scene>.zip``
(a mirror, a local copy as ``file:///...``).

Checks, in order. Neither TUM nor Microsoft publishes checksums for these files, and this
project has no copy of the originals to take them from, so none are built in: the
download's size must equal the server's ``Content-Length`` (or ``Content-Range`` total);
``--sha256 HEX`` checks a checksum you have; the archive's own CRCs (gzip, zip) are checked
while extracting, its members must lie inside the archive's one top folder, and the
extracted sequence must open with its reader and yield its first and last frame. The
SHA-256 of what was downloaded is recorded in ``DEST/<kind>/<name>.fetch.json`` so a later
download can be compared with it.

Downloads go to ``DEST/.fetch/<file>.part`` and are resumed with an HTTP ``Range``
request when run again after an interruption; a complete download is renamed to its final
name, extracted into a temporary folder beside the target and renamed into place only
after the checks pass, so the target appears complete or not at all. Archives are deleted
after extraction unless ``--keep-archive``.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import logging
import os
import re
import shutil
import sys
import tarfile
import tempfile
import urllib.error
import urllib.request
import zipfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from datasets.atomic_file import atomic_write_text
from datasets.errors import DatasetError

logger = logging.getLogger(__name__)

TUM_BASE_URL = "https://cvg.cit.tum.de/rgbd/dataset"
SEVEN_SCENES_BASE_URL = (
    "https://download.microsoft.com/download/2/8/5/28564B23-0828-408F-8631-23B1EFF1DAC8"
)
DATA_ENV = "TRUST3R_DATA"
DEFAULT_DEST = "data"
STAGING = ".fetch"
CHUNK = 1 << 20  # bytes per read
TIMEOUT = 60.0  # s without data before a download is given up (and can be resumed)

#: TUM RGB-D sequences by camera, as named on TUM's download page (without the
#: ``rgbd_dataset_freiburgN_`` prefix). Other ``rgbd_dataset_freiburgN_*`` names are fetched
#: too, with a warning.
TUM_SEQUENCES: dict[int, tuple[str, ...]] = {
    1: ("360", "desk", "desk2", "floor", "plant", "room", "rpy", "teddy", "xyz"),
    2: ("360_hemisphere", "360_kidnap", "coke", "desk", "desk_with_person", "dishes",
        "flowerbouquet", "flowerbouquet_brownbackground", "large_no_loop", "large_with_loop",
        "metallic_sphere", "metallic_sphere2", "pioneer_360", "pioneer_slam", "pioneer_slam2",
        "pioneer_slam3", "rpy", "xyz"),
    3: ("cabinet", "large_cabinet", "long_office_household", "nostructure_notexture_far",
        "nostructure_notexture_near_withloop", "nostructure_texture_far",
        "nostructure_texture_near_withloop", "sitting_halfsphere", "sitting_rpy",
        "sitting_static", "sitting_xyz", "structure_notexture_far", "structure_notexture_near",
        "structure_texture_far", "structure_texture_near", "teddy", "walking_halfsphere",
        "walking_rpy", "walking_static", "walking_xyz"),
}
#: Microsoft 7-Scenes scenes (Shotton et al., CVPR 2013).
SEVEN_SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
#: The calibration 7-Scenes publishes (its zips hold none); written as camera-intrinsics.txt.
SEVEN_SCENES_K = "585 0 320\n0 585 240\n0 0 1\n"

_TUM_NAME = re.compile(r"^(?:rgbd_dataset_)?(?:freiburg|fr)([123])_([a-z0-9_]+)$")
_SEQ_ZIP = re.compile(r"^seq-(\d+)\.zip$")

Progress = Callable[[str, int, "int | None"], None]


class FetchError(DatasetError):
    """A download, an archive or its check failed (names the URL or file and the rule)."""


@dataclass(frozen=True)
class Item:
    """One thing to fetch.

    Attributes:
        kind: "tum" or "7scenes". name: full name (``rgbd_dataset_freiburg1_rpy``,
            ``redkitchen``). form: "tgz", "bag" or "zip".
        urls: file name -> URL of every file to download.
        targets: the paths under DEST/<kind> the readers open.
    """

    kind: str
    name: str
    form: str
    urls: dict[str, str]
    targets: tuple[str, ...] = field(default=())


def tum_name(text: str) -> tuple[int, str]:
    """``fr1_rpy`` / ``freiburg1_rpy`` / ``rgbd_dataset_freiburg1_rpy`` -> (1, "rpy").

    Raises:
        FetchError: not a TUM RGB-D sequence name (lists the known ones).
    """
    match = _TUM_NAME.match(text.strip().lower())
    if match is None:
        raise FetchError(f"unknown TUM sequence {text!r}; known: {', '.join(known_tum())}")
    camera, short = int(match.group(1)), match.group(2)
    if short not in TUM_SEQUENCES[camera]:
        logger.warning("%s is not in this module's list of TUM sequences (%s); fetching "
                       "it anyway", text, ", ".join(f"fr{camera}_{s}" for s in
                                                    TUM_SEQUENCES[camera]))
    return camera, short


def known_tum() -> list[str]:
    return [f"fr{c}_{s}" for c, names in TUM_SEQUENCES.items() for s in names]


def _join(base: str, *parts: str) -> str:
    return "/".join([base.rstrip("/"), *parts])


def tum_item(text: str, *, bag: bool = False, base_url: str = TUM_BASE_URL) -> Item:
    """The files of one TUM sequence: its ``.tgz`` folder archive, or with ``bag`` its
    ROS 1 ``.bag`` and the ``-groundtruth.txt`` TUM publishes beside it."""
    camera, short = tum_name(text)
    name = f"rgbd_dataset_freiburg{camera}_{short}"
    where = f"freiburg{camera}"
    if bag:
        gt = f"{name}-groundtruth.txt"
        return Item("tum", name, "bag", {f"{name}.bag": _join(base_url, where, f"{name}.bag"),
                                         gt: _join(base_url, where, gt)},
                    (f"{name}.bag", gt))
    return Item("tum", name, "tgz", {f"{name}.tgz": _join(base_url, where, f"{name}.tgz")},
                (name,))


def seven_scenes_item(scene: str, *, base_url: str = SEVEN_SCENES_BASE_URL) -> Item:
    """The zip of one 7-Scenes scene."""
    scene = scene.strip().lower()
    if scene not in SEVEN_SCENES:
        raise FetchError(f"unknown 7-Scenes scene {scene!r}; known: {', '.join(SEVEN_SCENES)}")
    return Item("7scenes", scene, "zip", {f"{scene}.zip": _join(base_url, f"{scene}.zip")},
                (scene,))


# --------------------------------------------------------------------------- download


@dataclass(frozen=True)
class Download:
    """A finished download: ``path``, ``size`` in bytes, ``sha256`` hex, ``url``."""

    path: Path
    size: int
    sha256: str
    url: str


def _total_from(response, start: int) -> int | None:
    """Full size of the resource from a 200 (Content-Length) or 206 (Content-Range)."""
    content_range = response.headers.get("Content-Range")
    if content_range:
        match = re.match(r"bytes (\d+)-(\d+)/(\d+|\*)", content_range)
        if match and match.group(3) != "*":
            return int(match.group(3))
    length = response.headers.get("Content-Length")
    if length is not None and length.isdigit():
        return int(length) + start
    return None


def download(url: str, dest: Path, *, progress: Progress | None = None,
             timeout: float = TIMEOUT, sha256: str | None = None) -> Download:
    """Download ``url`` to ``dest``, resuming ``dest.part`` if an earlier run left one.

    The partial file is ``<dest>.part`` beside ``dest``; when the size is known the
    download must reach it exactly, and only then is the part renamed to ``dest``. An
    interrupted download keeps the part (run again to resume, by an HTTP Range request; a
    server that ignores the range sends the whole file, which restarts the part).

    Args:
        url: http(s):// or file:// URL.
        dest: final file.
        progress: called as ``progress(name, bytes_done, total_or_None)``.
        sha256: expected hex digest; a mismatch deletes the download and raises.

    Raises:
        FetchError: HTTP or network error (the part is kept), wrong size or checksum.
    """
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    start = part.stat().st_size if part.is_file() else 0
    request = urllib.request.Request(url, headers={"User-Agent": "trust3r-slam-fetch"})
    if start:
        request.add_header("Range", f"bytes={start}-")
    try:
        response = urllib.request.urlopen(request, timeout=timeout)  # noqa: S310 (user's URL)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and start:  # the part is already complete (or longer)
            part.unlink()
            return download(url, dest, progress=progress, timeout=timeout, sha256=sha256)
        raise FetchError(f"{url}: HTTP {exc.code} {exc.reason}") from None
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise FetchError(f"{url}: cannot connect ({reason})") from None
    with contextlib.closing(response):
        status = getattr(response, "status", None) or 200  # file:// answers without one
        if start and status != 206:
            logger.info("%s: the server ignored the resume request; starting again", url)
            start = 0
        total = _total_from(response, start)
        if total is not None:
            _check_space(dest.parent, total - start)
        digest = hashlib.sha256()
        if start:
            with open(part, "rb") as f:
                for block in iter(lambda: f.read(CHUNK), b""):
                    digest.update(block)
            logger.info("%s: resuming at %d bytes", dest.name, start)
        done = start
        try:
            with open(part, "ab" if start else "wb") as f:
                if progress is not None:
                    progress(dest.name, done, total)
                while True:
                    block = response.read(CHUNK)
                    if not block:
                        break
                    f.write(block)
                    digest.update(block)
                    done += len(block)
                    if progress is not None:
                        progress(dest.name, done, total)
                f.flush()
                os.fsync(f.fileno())
        except (OSError, urllib.error.URLError, ConnectionError) as exc:
            raise FetchError(
                f"{url}: download interrupted at {done} of {total or '?'} bytes ({exc}); "
                f"the partial file {part} is kept: run the same command again to resume"
            ) from None
        except Exception as exc:  # http.client.IncompleteRead is an HTTPException
            raise FetchError(
                f"{url}: download interrupted at {done} of {total or '?'} bytes "
                f"({type(exc).__name__}: {exc}); the partial file {part} is kept: run the "
                "same command again to resume"
            ) from None
    if total is not None and done != total:
        raise FetchError(
            f"{url}: download interrupted at {done} of {total} bytes (the connection closed "
            f"early); the partial file {part} is kept: run the same command again to resume"
        )
    hexdigest = digest.hexdigest()
    if sha256 is not None and hexdigest != sha256.lower():
        part.unlink()
        raise FetchError(f"{url}: SHA-256 {hexdigest} differs from the expected {sha256.lower()}; "
                         "the download was deleted")
    os.replace(part, dest)
    return Download(dest, done, hexdigest, url)


# --------------------------------------------------------------------------- archives


def _safe_member(name: str, archive: Path) -> PurePosixPath:
    path = PurePosixPath(name)
    if path.is_absolute() or ".." in path.parts or not path.parts:
        raise FetchError(f"{archive}: member {name!r} would land outside the target folder")
    return path


def _one_top(names: Sequence[str], archive: Path, expected: str) -> None:
    tops = {_safe_member(n, archive).parts[0] for n in names}
    if tops != {expected}:
        raise FetchError(f"{archive}: expected one top folder {expected!r}, found "
                         f"{', '.join(sorted(tops)) or 'nothing'}")


def extract_tgz(archive: Path, into: Path, top: str) -> Path:
    """Extract a TUM ``.tgz`` (one top folder ``top``) into ``into``; returns ``into/top``.

    One pass over the stream; reading it to the end checks the gzip CRC.

    Raises:
        FetchError: not a gzip tar, a corrupt stream, members outside ``top``, links or
            special files.
    """
    data_filter = {"filter": "data"} if hasattr(tarfile, "data_filter") else {}
    count = 0
    try:
        with tarfile.open(archive, "r:gz") as tar:
            for member in tar:
                path = _safe_member(member.name, archive)
                if path.parts[0] != top:
                    raise FetchError(f"{archive}: member {member.name!r} is outside the "
                                     f"expected top folder {top!r}")
                if not (member.isfile() or member.isdir()):
                    raise FetchError(f"{archive}: member {member.name!r} is not a plain "
                                     "file or folder")
                tar.extract(member, into, **data_filter)
                count += 1
            # tar stops at its end-of-archive blocks; the gzip CRC is checked at the end of
            # the stream, so read on to it (damage can also look like an early end).
            while tar.fileobj.read(CHUNK):
                pass
    except (tarfile.TarError, EOFError, OSError, zlib.error) as exc:
        raise FetchError(f"{archive}: not a valid .tgz archive ({exc})") from None
    if count == 0 or not (into / top).is_dir():
        raise FetchError(f"{archive}: holds no folder {top!r}")
    return into / top


def extract_zip(archive: Path, into: Path, top: str | None = None,
                members: Sequence[str] | None = None) -> None:
    """Extract a zip (or the named ``members`` of it) into ``into``. Every member's CRC is
    checked as it is read; with ``top`` all members must lie in that one top folder.

    Raises:
        FetchError: not a zip, a CRC mismatch, members outside the folder.
    """
    try:
        with zipfile.ZipFile(archive) as zf:
            names = zf.namelist()
            if top is not None:
                _one_top(names, archive, top)
            else:
                for n in names:
                    _safe_member(n, archive)
            zf.extractall(into, members=members)
    except (zipfile.BadZipFile, OSError, zlib.error) as exc:
        raise FetchError(f"{archive}: not a valid zip archive ({exc})") from None


# --------------------------------------------------------------------------- checks


def check_sequence(path: Path) -> int:
    """Open ``path`` with its reader and read the first and last frame; returns the
    number of frames.

    Raises:
        FetchError: the reader cannot open it or a frame cannot be read (with the reason).
    """
    from datasets.sequence import open_sequence

    try:
        seq = open_sequence(path)
        if len(seq) == 0:
            raise FetchError(f"{path}: holds no frames")
        seq[0]
        seq[len(seq) - 1]
        with contextlib.suppress(AttributeError):
            seq.close()
    except DatasetError as exc:
        if isinstance(exc, FetchError):
            raise
        raise FetchError(f"{path}: downloaded, but its reader cannot use it: {exc}") from None
    return len(seq)


# --------------------------------------------------------------------------- fetching


@dataclass(frozen=True)
class Fetched:
    """What ``fetch`` left: ``paths`` the readers open, ``frames`` per path, whether it was
    ``already`` there, and the ``manifest`` file."""

    item: Item
    paths: tuple[Path, ...]
    frames: tuple[int, ...]
    already: bool
    manifest: Path


def default_dest() -> Path:
    """``$TRUST3R_DATA`` if set, else ``./data``."""
    return Path(os.environ.get(DATA_ENV) or DEFAULT_DEST)


def _manifest_path(root: Path, item: Item) -> Path:
    return root / f"{item.name}.fetch.json"


def _write_json(path: Path, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")


def _check_space(root: Path, needed: int | None) -> None:
    if needed is None:
        return
    free = shutil.disk_usage(root).free
    if free < needed:
        raise FetchError(f"{root}: {free / 2**30:.1f} GiB free, the download needs about "
                         f"{needed / 2**30:.1f} GiB")


def fetch(item: Item, dest: Path, *, force: bool = False, keep_archive: bool = False,
          sha256: str | None = None, sequences: Sequence[int] | None = None,
          progress: Progress | None = None, timeout: float = TIMEOUT) -> Fetched:
    """Download, extract and check one ``Item`` into ``dest/<kind>/``.

    Args:
        item: from ``tum_item`` / ``seven_scenes_item``.
        dest: data root.
        force: fetch again even if the targets exist (they are replaced at the end).
        keep_archive: keep the downloaded archive in ``dest/.fetch``.
        sha256: expected SHA-256 of the (first) downloaded file.
        sequences: 7-Scenes only, the ``seq-XX`` numbers to extract (default all).
        progress: ``progress(file name, bytes done, total or None)``.

    Returns:
        ``Fetched``: the paths, their frame counts, and the manifest written.

    Raises:
        FetchError: download, archive or check failure; DatasetError from the readers.
    """
    root = Path(dest) / item.kind
    root.mkdir(parents=True, exist_ok=True)
    manifest = _manifest_path(root, item)
    if not force:
        already = _already(root, item, manifest, sequences)
        if already:
            frames = tuple(check_sequence(p) for p in already)
            for p, n in zip(already, frames):
                logger.info("%s: already there (%d frames)", p, n)
            return Fetched(item, tuple(already), frames, True, manifest)
    staging = Path(dest) / STAGING
    staging.mkdir(parents=True, exist_ok=True)
    downloads = {}
    for k, (file_name, url) in enumerate(item.urls.items()):
        target = staging / file_name
        expected = sha256 if k == 0 else None
        try:
            if target.is_file() and not force:  # complete: only finished downloads get here
                logger.info("reusing the finished download %s", target)
                downloads[file_name] = _finished(target, url, expected)
                continue
            logger.info("downloading %s", url)
            downloads[file_name] = download(url, target, progress=progress, timeout=timeout,
                                            sha256=expected)
        except FetchError as exc:
            if item.form == "bag" and file_name.endswith("-groundtruth.txt"):
                logger.warning("no ground-truth file (%s); the bag's /tf topic is used", exc)
                continue
            raise
    record = {"name": item.name, "kind": item.kind, "form": item.form,
              "fetched": datetime.datetime.now(datetime.timezone.utc).isoformat(
                  timespec="seconds"),
              "files": {n: {"url": d.url, "bytes": d.size, "sha256": d.sha256}
                        for n, d in downloads.items()},
              "checks": "size = Content-Length; archive CRCs; opened by its reader "
                        "(first and last frame); no official checksum is published"}
    try:
        if item.form == "tgz":
            installed = [_install_tgz(downloads[f"{item.name}.tgz"].path, root, item.name)]
        elif item.form == "bag":
            installed = [_install_bag(downloads, root, item.name)]
        else:
            installed = _install_7scenes(downloads[f"{item.name}.zip"].path, root, item.name,
                                         sequences)
    except DatasetError as exc:
        kept = ", ".join(str(d.path) for d in downloads.values() if d.path.exists())
        raise FetchError(f"{exc} (nothing was installed; the download is kept at {kept}: "
                         "--force downloads it again)" if kept else str(exc)) from None
    paths = tuple(p for p, _ in installed)
    frames = tuple(n for _, n in installed)
    record["paths"] = {str(p.relative_to(root)): n for p, n in installed}
    record["all_sequences"] = item.form != "zip" or sequences is None
    _write_json(manifest, record)
    if not keep_archive:
        for d in downloads.values():
            d.path.unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            staging.rmdir()
    return Fetched(item, paths, frames, False, manifest)


def _already(root: Path, item: Item, manifest: Path,
             sequences: Sequence[int] | None) -> list[Path]:
    """The paths of ``item`` already under ``root`` (all of those asked for), or []."""
    if item.form != "zip":
        target = root / item.targets[0]
        return [target] if target.exists() else []
    scene = root / item.name
    if sequences is not None:
        wanted = [scene / f"seq-{n:02d}" for n in sequences]
    elif manifest.is_file():  # the whole scene was fetched before: what it recorded
        try:
            record = json.loads(manifest.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return []
        if not record.get("all_sequences"):
            return []
        wanted = [root / p for p in record.get("paths", {})]
    else:
        return []
    return wanted if wanted and all(p.is_dir() for p in wanted) else []


def _replace_dir(tmp: Path, target: Path) -> None:
    """Put the folder ``tmp`` at ``target``; an old ``target`` is removed only after."""
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(target, old)
    os.replace(tmp, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _finished(path: Path, url: str, sha256: str | None) -> Download:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            digest.update(block)
    if sha256 is not None and digest.hexdigest() != sha256.lower():
        path.unlink()
        raise FetchError(f"{path}: SHA-256 {digest.hexdigest()} differs from the expected "
                         f"{sha256.lower()}; the file was deleted")
    return Download(path, path.stat().st_size, digest.hexdigest(), url)


def _install_tgz(archive: Path, root: Path, name: str) -> tuple[Path, int]:
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=root))
    try:
        folder = extract_tgz(archive, tmp, name)
        frames = check_sequence(folder)
        _replace_dir(folder, root / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root / name, frames


def _install_bag(downloads: dict[str, Download], root: Path, name: str) -> tuple[Path, int]:
    """Check the bag (with its ground truth beside it) in a temporary folder under
    ``root``, then move the files into place (the downloads are moved, not copied)."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=root))
    try:
        for file_name, d in downloads.items():
            (tmp / file_name).symlink_to(d.path.resolve())
        frames = check_sequence(tmp / f"{name}.bag")
        for file_name, d in downloads.items():
            shutil.move(d.path, root / file_name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root / f"{name}.bag", frames


def _install_7scenes(archive: Path, root: Path, scene: str,
                     sequences: Sequence[int] | None) -> list[tuple[Path, int]]:
    """Extract the chosen ``seq-XX.zip`` of a scene zip one at a time (so the extra space
    is one inner archive), each into ``root/scene/seq-XX`` after its check."""
    try:
        with zipfile.ZipFile(archive) as zf:
            names = zf.namelist()
    except (zipfile.BadZipFile, OSError) as exc:
        raise FetchError(f"{archive}: not a valid zip archive ({exc})") from None
    _one_top(names, archive, scene)
    inner = {int(m.group(1)): n for n in names
             if (m := _SEQ_ZIP.match(PurePosixPath(n).name)) and PurePosixPath(n).parent.name
             == scene}
    if not inner:
        raise FetchError(f"{archive}: holds no {scene}/seq-XX.zip archives")
    chosen = sorted(inner) if sequences is None else list(sequences)
    missing = [n for n in chosen if n not in inner]
    if missing:
        raise FetchError(f"{archive}: no sequence(s) {', '.join(map(str, missing))}; it "
                         f"holds {', '.join(str(n) for n in sorted(inner))}")
    extras = [n for n in names if PurePosixPath(n).parent.name == scene
              and not _SEQ_ZIP.match(PurePosixPath(n).name) and not n.endswith("/")]
    target = root / scene
    target.mkdir(exist_ok=True)
    paths = []
    for n in chosen:
        name = f"seq-{n:02d}"
        tmp = Path(tempfile.mkdtemp(prefix=f".{scene}-{name}.", dir=root))
        try:
            extract_zip(archive, tmp, top=scene, members=[inner[n]])
            extract_zip(tmp / inner[n], tmp / "out", top=name)
            (tmp / inner[n]).unlink()
            (tmp / "out" / name / "camera-intrinsics.txt").write_text(SEVEN_SCENES_K)
            frames = check_sequence(tmp / "out" / name)
            _replace_dir(tmp / "out" / name, target / name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        paths.append((target / name, frames))
    if extras:  # TrainSplit.txt, TestSplit.txt, ...
        tmp = Path(tempfile.mkdtemp(prefix=f".{scene}.", dir=root))
        try:
            extract_zip(archive, tmp, top=scene, members=extras)
            for n in extras:
                os.replace(tmp / n, target / PurePosixPath(n).name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return paths


if __name__ == "__main__":
    # ``python -m datasets.fetch``: the command line's home is trust3r_cli.main_fetch.
    from trust3r_cli.main_fetch import main as _main

    sys.exit(_main(prog="python -m datasets.fetch"))
