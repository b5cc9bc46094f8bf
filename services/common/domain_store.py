"""Versioned domain artifacts: what the learner writes and the planner reads.

    <out>/versions/<version>/manifest.json   hashes, inputs, metrics, task type -> domain files
    <out>/versions/<version>/*.hddl, *.json
    <out>/LATEST                             the name of the last good version

A version is written into a temporary directory, every file fsynced, renamed into place, and
LATEST replaced atomically after that (each directory fsynced too): a crash at any point, power
loss included, leaves the last good version in force. Writers hold the store's lock, so two
never pick the same version; leftovers of a killed writer are removed by the next. Reading
verifies every file against the manifest's sha256; a LATEST that fails falls back to the newest
version that verifies. Only what the manifest hashes is read: a domain file it does not list is
refused, and so is a symlink anywhere in a version (a link would let a version name any file
its reader can read)."""

from __future__ import annotations

import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

MANIFEST = "manifest.json"
LATEST = "LATEST"
LOCK = ".lock"
VERSION_NAME = re.compile(r"v\d{4,8}")
FILE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")  # a plain name inside the version directory
CLASS_NAME = re.compile(r"[A-Za-z]{1,64}")  # an ALFRED class, as the manifest's accepts name them
MAX_ACCEPTS = 10_000  # (object, receptacle) class pairs: ALFRED has about 100 x 30
log = logging.getLogger("htnlift.domain_store")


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
    def accepts(self) -> frozenset[tuple[str, str]]:
        """The (object class, receptacle class) pairs the demonstrations put beyond the
        ontology's lists (checked by _read); none for a version written before they were kept."""
        return frozenset((o, r) for o, r in self.manifest.get("accepts", []))

    @property
    def task_types(self) -> list[str]:
        return sorted(self.manifest.get("domains", {}))

    @property
    def manifest_sha256(self) -> str:
        return hashlib.sha256((self.directory / MANIFEST).read_bytes()).hexdigest()


def sha256_file(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def version_number(name: str) -> int:
    """v0007 -> 7; -1 for a name that is not a version."""
    return int(name[1:]) if VERSION_NAME.fullmatch(name or "") else -1


def resolve(path: Path | str) -> DomainVersion:
    """A version directory (holding manifest.json), or a store (its LATEST version, or the newest
    older one that verifies when LATEST does not). Every file is checked against its hash."""
    p = Path(path)
    if (p / MANIFEST).is_file():
        return _read(p)
    latest = p / LATEST
    if not latest.is_file():
        raise DomainStoreError(f"{p} is neither a domain version (no {MANIFEST}) nor a store (no {LATEST})")
    name = latest.read_text(errors="replace").strip()
    if not VERSION_NAME.fullmatch(name):
        first = DomainStoreError(f"{latest} names {name[:40]!r}, not a version")
    else:
        try:
            return _read(p / "versions" / name)
        except DomainStoreError as exc:
            first = exc
    for older in sorted(_versions(p), key=version_number, reverse=True):
        if version_number(older) >= version_number(name) >= 0:
            continue
        try:
            good = _read(p / "versions" / older)
        except DomainStoreError:
            continue
        log.warning("LATEST does not verify; using the last good version", extra={"error": str(first), "to": older})
        return good
    raise first


def _versions(store: Path) -> list[str]:
    d = store / "versions"
    return [e.name for e in d.iterdir() if e.is_dir() and VERSION_NAME.fullmatch(e.name)] if d.is_dir() else []


def _plain_file(directory: Path, name: str) -> bool:
    """name is a regular file directly in directory, not a symlink (nor through one)."""
    path = directory / name
    return not path.is_symlink() and path.is_file() and path.resolve().parent == directory.resolve()


def _read(directory: Path) -> DomainVersion:
    if (directory / MANIFEST).is_symlink():
        raise DomainStoreError(f"{directory / MANIFEST} is a symlink; a version holds its own files")
    try:
        manifest = json.loads((directory / MANIFEST).read_text())
    except (OSError, ValueError) as exc:
        raise DomainStoreError(f"cannot read {directory / MANIFEST}: {exc}") from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("domains", {}), dict):
        raise DomainStoreError(f"{directory / MANIFEST}: not a manifest")
    hashes = manifest.get("files", {})
    if not isinstance(hashes, dict):
        raise DomainStoreError(f"{directory / MANIFEST}: files is not a table of hashes")
    for task_type, entry in manifest.get("domains", {}).items():
        files = entry.get("files", []) if isinstance(entry, dict) else entry
        if not isinstance(files, list):
            raise DomainStoreError(f"{directory / MANIFEST}: the files of {task_type} are not a list")
        for f in files:
            if not isinstance(f, str) or not FILE_NAME.fullmatch(f):  # no paths out of the version
                raise DomainStoreError(f"{directory / MANIFEST}: {task_type} names {str(f)[:60]!r}, not a file here")
            if not (directory / f).is_file():
                raise DomainStoreError(f"{directory / MANIFEST}: domain file {f} of {task_type} is missing")
            if f not in hashes:  # it would be read unverified
                raise DomainStoreError(f"{directory / MANIFEST}: domain file {f} of {task_type} has no sha256 in files")
    accepts = manifest.get("accepts", [])
    if not isinstance(accepts, list) or len(accepts) > MAX_ACCEPTS:
        raise DomainStoreError(f"{directory / MANIFEST}: accepts is not a list of at most {MAX_ACCEPTS} pairs")
    for pair in accepts:
        if not (
            isinstance(pair, list)
            and len(pair) == 2
            and all(isinstance(c, str) and CLASS_NAME.fullmatch(c) for c in pair)
        ):
            raise DomainStoreError(
                f"{directory / MANIFEST}: accepts holds {str(pair)[:60]!r}, not a pair of class names"
            )
    for name, digest in hashes.items():  # a version written by write_version carries them all
        if not isinstance(name, str) or not FILE_NAME.fullmatch(name) or not (directory / name).is_file():
            raise DomainStoreError(f"{directory / MANIFEST}: hashed file {str(name)[:60]!r} is missing")
        if not _plain_file(directory, name):
            raise DomainStoreError(f"{directory / name} is a symlink; a version holds its own files")
        if sha256_file(directory / name) != digest:
            raise DomainStoreError(f"{directory / name} does not match its sha256 in the manifest")
    return DomainVersion(manifest.get("version", directory.name), directory, manifest)


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durably(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


@contextmanager
def store_lock(store: Path) -> Iterator[None]:
    """The store's writer lock (an flock: released when the holder dies)."""
    store.mkdir(parents=True, exist_ok=True)
    fd = os.open(store / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _clean_leftovers(store: Path) -> None:
    """Temporary directories and files of writers that died (none is alive: we hold the lock)."""
    for parent in (store, store / "versions"):
        if not parent.is_dir():
            continue
        for e in parent.iterdir():
            if e.name.startswith(".") and ".tmp-" in e.name:
                shutil.rmtree(e, ignore_errors=True) if e.is_dir() else e.unlink(missing_ok=True)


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
    for name in files:
        if not FILE_NAME.fullmatch(name) or name == MANIFEST:
            raise DomainStoreError(f"{name!r} is not a plain file name for a version")
    with store_lock(store):
        (store / "versions").mkdir(parents=True, exist_ok=True)
        _clean_leftovers(store)
        version = next_version(store)
        tmp = store / "versions" / f".{version}.tmp-{os.getpid()}"
        tmp.mkdir()
        hashes = {}
        try:
            for name, content in files.items():
                data = content.encode() if isinstance(content, str) else content
                _write_durably(tmp / name, data)
                hashes[name] = hashlib.sha256(data).hexdigest()
            manifest = {
                **manifest,
                "version": version,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "files": hashes,
            }
            _write_durably(tmp / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True).encode())
            _fsync_dir(tmp)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        final = store / "versions" / version
        os.replace(tmp, final)
        _fsync_dir(store / "versions")
        latest_tmp = store / f".{LATEST}.tmp-{os.getpid()}"
        _write_durably(latest_tmp, (version + "\n").encode())
        os.replace(latest_tmp, store / LATEST)
        _fsync_dir(store)
        return _read(final)
