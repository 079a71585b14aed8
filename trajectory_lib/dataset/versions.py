"""Published dataset versions: immutable manifests, a current pointer, reader pins, gc.

This module owns the layout of a shard folder (``shard_manifest``'s folder in the catalog, one
per data format; the shard and manifest schemas are in shards.py)::

    05_model_input/shards/<format>/
    ├── manifest.json                 the current version: a copy of its manifest-<version>.json,
    │                                 replaced atomically (write, fsync, rename) when a build publishes
    ├── manifest-<version>.json       one per published version, written once, never modified
    ├── shard-<index>-<content>.h5    content-named shards, shared by every version that names them
    ├── .version-<version>.lock       a reader of a version holds a shared flock on it (a pin)
    └── .lock                         the writer's exclusive flock (a build's publish, or a gc)

A published version is immutable: a build writes its new shards under new (content) names,
then the version's manifest, then the pointer, and deletes nothing a version names. A reader
pins the version it reads (:func:`pinned`): a shared ``flock``, which the kernel drops when the
process ends, so a crash or a kill -9 never leaves a pin behind. :func:`collect_garbage`
(``flow dataset gc``) removes a version only when it is not current, not in ``keep`` (the
caller passes the versions that models were trained on) and not pinned: it takes the version's
lock exclusively without waiting, and skips the version when a reader holds it. Then it removes
the shard files no remaining version names.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trajectory_lib.core.fileio import exclusive_lock, write_json_atomic

CURRENT = "manifest.json"
WRITER_LOCK = ".lock"


class DatasetVersionGone(FileNotFoundError):
    """The dataset version a reader asked for was removed (by ``flow dataset gc``)."""


def version_manifest(folder: str | os.PathLike[str], version: str) -> Path:
    """The immutable manifest of one published version."""
    return Path(folder) / f"manifest-{version}.json"


def _pin_file(folder: Path, version: str) -> Path:
    return folder / f".version-{version}.lock"


def publish(manifest: dict[str, Any], pointer: str | os.PathLike[str]) -> Path:
    """Write the version's manifest (once), then switch the current pointer to it; the caller
    holds the writer lock. Returns the version's manifest path."""
    pointer = Path(pointer)
    path = version_manifest(pointer.parent, manifest["dataset_version"])
    if not path.exists() or json.loads(path.read_text()) != manifest:
        write_json_atomic(manifest, path)  # equal version, other bookkeeping (e.g. a rewritten damaged shard)
    write_json_atomic(manifest, pointer)
    return path


def manifests(folder: str | os.PathLike[str]) -> dict[str, dict[str, Any]]:
    """{version: manifest} of every published version in the folder (the current one included,
    also when it was published before versions had their own file)."""
    folder = Path(folder)
    out = {}
    for p in sorted(folder.glob("manifest-*.json")):
        try:
            m = json.loads(p.read_text())
            out[m["dataset_version"]] = m
        except (OSError, ValueError, KeyError):
            continue  # unreadable: not a version (gc leaves it alone; verify names it)
    current = current_manifest(folder)
    if current is not None:
        out.setdefault(current["dataset_version"], current)
    return out


def current_manifest(folder: str | os.PathLike[str]) -> dict[str, Any] | None:
    try:
        return json.loads((Path(folder) / CURRENT).read_text())
    except (OSError, ValueError):
        return None


def named_files(folder: str | os.PathLike[str]) -> set[str]:
    """Every shard file a published version names."""
    return {e["file"] for m in manifests(folder).values() for e in m["shards"]}


def _manifest_of(folder: Path, version: str) -> Path:
    """The version's own manifest; the current pointer for a version published before versions
    had their own file (it can only be the current one)."""
    path = version_manifest(folder, version)
    return path if path.exists() else folder / CURRENT


def resolve(folder: str | os.PathLike[str], version: str | None) -> Path:
    """The manifest of ``version`` (a prefix is enough), or of the current version (None)."""
    folder = Path(folder)
    if version is None:
        m = current_manifest(folder)
        if m is None:
            raise FileNotFoundError(f"no published dataset in {folder}")
        return _manifest_of(folder, m["dataset_version"])
    hits = [v for v in manifests(folder) if v.startswith(version)]
    if len(hits) != 1:
        raise DatasetVersionGone(f"dataset version {version!r}: {'no' if not hits else 'more than one'} published "
                                 f"version in {folder} matches (published: {', '.join(sorted(manifests(folder)))})")
    return _manifest_of(folder, hits[0])


@contextmanager
def pinned(manifest_path: str | os.PathLike[str]) -> Iterator[Path]:
    """Hold the version a manifest names while inside; yields that version's own manifest path.

    ``manifest_path`` is the current pointer (the version current now is pinned) or a version's
    manifest (that version; DatasetVersionGone if it was removed). A gc cannot remove a pinned
    version; a build may publish a newer one meanwhile (the pinned one stays whole)."""
    path = Path(manifest_path)
    folder = path.parent
    for _ in range(10):  # a gc between reading the pointer and pinning: read it again
        try:
            manifest = json.loads(path.read_text())
        except FileNotFoundError:
            raise DatasetVersionGone(f"{path}: this dataset version was removed (flow dataset gc)") from None
        version = manifest["dataset_version"]
        own = version_manifest(folder, version)
        if path.name == CURRENT and not own.exists():
            write_json_atomic(manifest, own)  # a folder published before versions had their own file
        fd = os.open(_pin_file(folder, version), os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)
            if own.exists():  # a gc removes the manifest before it lets go of the lock
                yield own
                return
        finally:
            os.close(fd)
        if path.name != CURRENT:
            raise DatasetVersionGone(f"{path}: this dataset version was removed (flow dataset gc)")
    raise DatasetVersionGone(f"{path}: the current dataset version kept changing while it was being pinned")


def is_pinned(folder: str | os.PathLike[str], version: str) -> bool:
    """A reader holds the version now (probed without waiting)."""
    lock = _pin_file(Path(folder), version)
    if not lock.exists():
        return False
    fd = os.open(lock, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


@dataclass
class VersionInfo:
    version: str
    manifest: Path
    n_trajectories: int
    bytes: int  # of its shards (shared shards count in each version naming them)
    published: float  # mtime of its manifest, seconds since the epoch
    current: bool
    pinned: bool


def list_versions(folder: str | os.PathLike[str]) -> list[VersionInfo]:
    """The published versions, oldest first."""
    folder = Path(folder)
    cur = current_manifest(folder)
    rows = []
    for v, m in manifests(folder).items():
        path = _manifest_of(folder, v)
        rows.append(VersionInfo(v, path, int(m["n_trajectories"]), int(m["bytes"]), path.stat().st_mtime,
                                cur is not None and cur["dataset_version"] == v, is_pinned(folder, v)))
    return sorted(rows, key=lambda r: (r.published, r.version))


@dataclass
class GcReport:
    removed: list[str] = field(default_factory=list)  # versions
    kept: dict[str, str] = field(default_factory=dict)  # version -> why
    files_removed: list[str] = field(default_factory=list)
    bytes_freed: int = 0
    dry_run: bool = False


def collect_garbage(folder: str | os.PathLike[str], keep: Iterable[str] = (), *, dry_run: bool = False) -> GcReport:
    """Remove the versions that are not current, not in ``keep`` and not pinned, then every shard
    file no remaining version names (and temporary files of killed writes). Waits for a build
    that is publishing (the writer lock)."""
    folder = Path(folder)
    report = GcReport(dry_run=dry_run)
    keep = set(keep)
    with exclusive_lock(folder / WRITER_LOCK):
        cur = current_manifest(folder)
        for v in manifests(folder):
            if cur is not None and v == cur["dataset_version"]:
                report.kept[v] = "current"
            elif v in keep:
                report.kept[v] = "a model was trained on it"
            elif not _remove_version(folder, v, dry_run):
                report.kept[v] = "a reader holds it"
            else:
                report.removed.append(v)
        alive = {e["file"] for v, m in manifests(folder).items() if v not in report.removed for e in m["shards"]}
        for p in sorted(folder.glob("shard-*.h5")) + sorted(folder.glob("*.tmp")):
            if p.name not in alive:
                report.files_removed.append(p.name)
                report.bytes_freed += p.stat().st_size
                if not dry_run:
                    p.unlink(missing_ok=True)
    return report


def _remove_version(folder: Path, version: str, dry_run: bool) -> bool:
    """Remove one version's manifest if no reader pins it; False if one does."""
    lock = _pin_file(folder, version)
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        if not dry_run:
            version_manifest(folder, version).unlink(missing_ok=True)  # before the lock: see pinned()
            lock.unlink(missing_ok=True)
        return True
    finally:
        os.close(fd)
