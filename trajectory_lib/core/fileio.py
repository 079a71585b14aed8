"""Small file helpers shared by the modules that own on-disk formats: atomic writes, checksums."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def sha256_file(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_npz_atomic(path: str | os.PathLike[str], arrays: dict[str, Any]) -> Path:
    """An uncompressed .npz (what np.savez writes, np.load reads) under a temporary name, then
    renamed: never a half file under the real name. Unlike np.savez, whose zip entries carry
    the current time, equal arrays give equal bytes, so a file's sha256 names its content."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, value in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_EPOCH)
            with zf.open(info, "w", force_zip64=True) as fh:
                np.lib.format.write_array(fh, np.asanyarray(value), allow_pickle=False)
    os.replace(tmp, path)
    return path


_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)  # the earliest zip timestamp


def load_npz_mapped(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The arrays of an uncompressed .npz (as :func:`save_npz_atomic` writes) memory-mapped
    read-only: a slice reads only its pages. A category's waypoint file at paper scale is
    ~700 MB, and a planning batch needs ~0.3 % of it (np.load would read it all: ~1.5 s)."""
    arrays: dict[str, np.ndarray] = {}
    with open(path, "rb") as fh, zipfile.ZipFile(fh) as zf:
        for info in zf.infolist():
            if info.compress_type != zipfile.ZIP_STORED:
                raise ValueError(f"{path}: member {info.filename} is compressed; it cannot be mapped")
            fh.seek(info.header_offset)
            local = fh.read(30)  # the local file header: 30 bytes, then the name and the extra field
            if local[:4] != b"PK\x03\x04":
                raise ValueError(f"{path}: member {info.filename} has no local header")
            fh.seek(info.header_offset + 30 + int.from_bytes(local[26:28], "little")
                    + int.from_bytes(local[28:30], "little"))
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version == (2, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            else:
                raise ValueError(f"{path}: member {info.filename} has .npy format {version}")
            if dtype.hasobject:
                raise ValueError(f"{path}: member {info.filename} holds Python objects")
            name = info.filename.removesuffix(".npy")
            if int(np.prod(shape)) == 0 or dtype.itemsize == 0:
                arrays[name] = np.zeros(shape, dtype)  # mmap cannot map zero bytes
            else:
                arrays[name] = np.memmap(fh.name, dtype=dtype, mode="r", offset=fh.tell(), shape=shape,
                                         order="F" if fortran else "C")
    return arrays


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write to a temporary name, fsync, rename: a failed or killed write leaves the previous
    file whole (and no temporary behind, when the failure is an exception)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(obj: Any, path: str | os.PathLike[str]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(json.dumps(obj, indent=2) + "\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def fsync_tree(root: str | os.PathLike[str]) -> None:
    """fsync every file under ``root``, then every folder (their entries), deepest first."""
    root = Path(root)
    folders = [root]
    for dirpath, dirnames, filenames in os.walk(root):
        folders += [Path(dirpath) / d for d in dirnames]
        for name in filenames:
            fd = os.open(Path(dirpath) / name, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


@contextmanager
def exclusive_lock(path: str | os.PathLike[str], on_wait: Callable[[], None] | None = None) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (created if missing) while inside; a second holder
    waits, after ``on_wait()``. The kernel drops the lock when its process ends, so a crash or a
    kill -9 never leaves one behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if on_wait is not None:
                on_wait()
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock
