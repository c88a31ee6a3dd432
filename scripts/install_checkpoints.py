#!/usr/bin/env python
"""Install head checkpoints trained into other folders as the shipped ones.

    python scripts/install_checkpoints.py cache/ck_A cache/ck_P2 [--into uncertainty/checkpoints]

Each source folder holds checkpoints written by ``python -m uncertainty.training --out-dir
DIR`` (with a copy of the shipped backbone and its manifest entry). Every non-backbone entry
of a source manifest is copied with its file into the target, after checking that the
source was trained on the target's backbone (same sha256) and that the file matches its
recorded sha256. Entries the sources do not name stay as they are. The manifest is
replaced atomically.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path

MANIFEST = "manifest.json"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def install(sources: list[Path], target: Path) -> list[str]:
    manifest = json.loads((target / MANIFEST).read_text())
    backbone_sha = manifest["models"]["backbone"]["sha256"]
    installed = []
    for source in sources:
        src = json.loads((source / MANIFEST).read_text())
        src_backbone = src["models"].get("backbone", {}).get("sha256")
        if src_backbone != backbone_sha:
            raise SystemExit(f"error: {source / MANIFEST}: backbone sha256 {src_backbone} "
                             f"is not the target's {backbone_sha}")
        for name, entry in sorted(src["models"].items()):
            if name == "backbone":
                continue
            path = source / entry["file"]
            if _sha256(path) != entry["sha256"]:
                raise SystemExit(f"error: {path}: sha256 does not match its manifest entry")
            shutil.copyfile(path, target / entry["file"])
            manifest["models"][name] = entry
            installed.append(f"{name} ({entry['bytes'] / 1e6:.2f} MB) from {source}")
    tmp = target / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    tmp.replace(target / MANIFEST)
    return installed


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("sources", nargs="+", type=Path)
    p.add_argument("--into", type=Path,
                   default=Path(__file__).resolve().parents[1] / "uncertainty" / "checkpoints")
    args = p.parse_args(argv)
    for line in install(args.sources, args.into):
        print("installed", line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
