"""Versioned domain artifacts: what the learner writes and the planner reads.

    <out>/versions/<version>/manifest.json   hashes, inputs, metrics, task type -> domain files
    <out>/versions/<version>/*.hddl, *.json
    <out>/LATEST                             the name of the last good version

A version is written into a temporary directory and renamed into place, and LATEST is replaced
atomically after that: a crash mid-run leaves the last good version in force."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

MANIFEST = "manifest.json"
LATEST = "LATEST"


class DomainStoreError(ValueError):
    pass


@dataclass(frozen=True)
class DomainVersion:
    version: str
    directory: Path
    manifest: dict

    def domain_files(self, task_type: str) -> list[Path]:
        entry = self.manifest.get("domains", {}).get(task_type)
        if entry is None:
            return []
        files = entry["files"] if isinstance(entry, dict) else entry
        return [self.directory / f for f in files]

    @property
    def task_types(self) -> list[str]:
        return sorted(self.manifest.get("domains", {}))

    @property
    def manifest_sha256(self) -> str:
        return hashlib.sha256((self.directory / MANIFEST).read_bytes()).hexdigest()


def sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def resolve(path: Path | str) -> DomainVersion:
    """A version directory (holding manifest.json), or a store (its LATEST version)."""
    p = Path(path)
    if (p / MANIFEST).is_file():
        return _read(p)
    latest = p / LATEST
    if latest.is_file():
        name = latest.read_text().strip()
        return _read(p / "versions" / name)
    raise DomainStoreError(f"{p} is neither a domain version (no {MANIFEST}) nor a store (no {LATEST})")


def _read(directory: Path) -> DomainVersion:
    try:
        manifest = json.loads((directory / MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        raise DomainStoreError(f"cannot read {directory / MANIFEST}: {exc}") from None
    for task_type, entry in manifest.get("domains", {}).items():
        files = entry["files"] if isinstance(entry, dict) else entry
        for f in files:
            if not (directory / f).is_file():
                raise DomainStoreError(f"{directory / MANIFEST}: domain file {f} of {task_type} is missing")
    return DomainVersion(manifest.get("version", directory.name), directory, manifest)


def next_version(store: Path) -> str:
    versions = store / "versions"
    existing = (
        [d.name for d in versions.iterdir() if d.is_dir() and d.name.startswith("v")] if versions.is_dir() else []
    )
    numbers = [int(n[1:]) for n in existing if n[1:].isdigit()]
    return f"v{max(numbers, default=0) + 1:04d}"


def write_version(store: Path, files: dict[str, str | bytes], manifest: dict) -> DomainVersion:
    """Write files and a manifest (with their hashes) as a new version; then point LATEST at it."""
    store = Path(store)
    (store / "versions").mkdir(parents=True, exist_ok=True)
    version = next_version(store)
    tmp = store / "versions" / f".{version}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    hashes = {}
    try:
        for name, content in files.items():
            data = content.encode() if isinstance(content, str) else content
            (tmp / name).write_bytes(data)
            hashes[name] = hashlib.sha256(data).hexdigest()
        manifest = {
            **manifest,
            "version": version,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "files": hashes,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True))
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    final = store / "versions" / version
    os.replace(tmp, final)
    latest_tmp = store / f".{LATEST}.tmp-{os.getpid()}"
    latest_tmp.write_text(version + "\n")
    os.replace(latest_tmp, store / LATEST)
    return _read(final)
