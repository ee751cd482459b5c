"""``models/manifest.json``: every shipped file with its role, variant, dtype, sha256, size and
parity figures. The runtime (``pew_runtime.contract.models.load_model_set``) verifies size and
sha256 before it parses a file, so a half-copied or swapped model is caught before it drives a
robot.

Exporting into a directory that already has a manifest keeps the entries of files this run did
not write, as long as those files still match them; stale entries are dropped.
"""

from __future__ import annotations

import json
import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from export.metadata import git_commit, package_version
from export.pipeline import Exported
from pew_runtime.contract.models import (
    FORMAT_VERSION,
    MANIFEST_NAME,
    ModelError,
    read_manifest,
    verify_file,
)


def _kept_entries(directory: Path, written: set[str]) -> tuple[list[dict[str, Any]], list[str]]:
    if not (directory / MANIFEST_NAME).exists():
        return [], []
    try:
        old = read_manifest(directory)["models"]
    except ModelError as exc:
        return [], [f"replaced an unreadable manifest ({exc})"]
    kept, dropped = [], []
    for entry in old:
        if entry["file"] in written:
            continue
        try:
            verify_file(directory, entry)
            kept.append(entry)
        except ModelError:
            dropped.append(f"dropped stale manifest entry {entry['file']}")
    return kept, dropped


def write_manifest(directory: Path, exported: list[Exported]) -> tuple[Path, list[str]]:
    """Write the manifest for ``exported`` (plus still-valid older entries); returns notes."""
    directory = Path(directory)
    entries = [e.manifest_entry(directory) for e in exported]
    kept, notes = _kept_entries(directory, {e["file"] for e in entries})
    manifest = {
        "format_version": FORMAT_VERSION,
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "git_commit": git_commit(),
        "package_version": package_version(),
        "models": sorted([*kept, *entries], key=lambda e: e["file"]),
    }
    path = directory / MANIFEST_NAME
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
    os.replace(tmp, path)
    return path, notes
