"""Moving a job's files between fedsim's results directory and a copy of it on another node.

Files travel as one uncompressed tar of paths relative to the run directory; extraction
refuses absolute names, links and anything that would land outside the target directory
(tarfile's ``data`` filter).
"""

from __future__ import annotations

import hashlib
import io
import os
import tarfile
from collections.abc import Collection, Iterable, Iterator
from pathlib import Path


def _files(root: Path, paths: Iterable[str], exclude: Collection[str]) -> Iterator[str]:
    """The regular files at or under ``paths`` (relative to ``root``), sorted, without
    ``exclude``; missing paths, and directories removed while they are read, are skipped."""
    for rel in paths:
        top = root / rel
        if top.is_file():
            found = [top]
        else:  # os.walk ignores what vanishes under it (a robot replacing its checkpoint)
            found = sorted(
                Path(d) / f for d, _, files in os.walk(top) for f in files if _regular(Path(d) / f)
            )
        for path in found:
            name = path.relative_to(root).as_posix()
            if name not in exclude:
                yield name


def _regular(path: Path) -> bool:
    return path.is_file() and not path.is_symlink()


def pack(root: Path, paths: Iterable[str], exclude: Collection[str] = ()) -> bytes:
    """A tar of the files at or under ``paths`` (relative to ``root``), without ``exclude``.
    A running job writes while it is packed: a file removed meanwhile (a temporary file
    renamed into place) is left out; the next pack has what replaced it."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for name in _files(root, paths, exclude):
            try:
                tar.add(root / name, arcname=name, recursive=False)
            except FileNotFoundError:
                continue
    return buffer.getvalue()


def unpack(data: bytes, root: Path) -> list[str]:
    """Extract a :func:`pack` tar into ``root``; returns the names of its files."""
    if not data:
        return []
    root.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r") as tar:
        members = tar.getmembers()
        tar.extractall(root, filter="data")
    return [m.name for m in members if m.isfile()]


def stamp(root: Path, paths: Iterable[str], exclude: Collection[str] = ()) -> str:
    """A cheap signature of the files at or under ``paths``: it changes when one is added,
    removed, resized or rewritten."""
    parts = []
    for name in _files(root, paths, exclude):
        try:
            info = os.stat(root / name)
        except OSError:  # removed meanwhile: the next stamp tells
            continue
        parts.append(f"{name}:{info.st_size}:{info.st_mtime_ns}")
    return hashlib.blake2b("\n".join(parts).encode(), digest_size=16).hexdigest()


MIRROR_CHECK = 4096
"""Bytes at the end of a mirrored copy compared with the source before it is appended to."""


def mirror(source: Path, target: Path) -> list[str]:
    """Bring ``target`` up to date with the regular files under ``source`` (missing: nothing
    to do); returns the names (relative) of the files it wrote. Files that only grow (a
    TensorBoard event file) are appended to in place, so a reader following ``target``
    (``tensorboard --logdir``) sees them grow as it would the writer's own; a file whose
    copy no longer matches the source's start is copied anew."""
    written = []
    for name in _files(source, ["."], ()):
        src, dst = source / name, target / name
        try:
            with open(src, "rb") as fh:
                have = dst.stat().st_size if dst.is_file() else -1
                size = os.fstat(fh.fileno()).st_size
                if have == size:
                    continue
                grows = 0 <= have < size and _same_end(fh, dst, have)
                fh.seek(have if grows else 0)
                dst.parent.mkdir(parents=True, exist_ok=True)
                with open(dst, "ab" if grows else "wb") as out:
                    out.write(fh.read(size - (have if grows else 0)))
        except FileNotFoundError:  # removed meanwhile: the next mirror tells
            continue
        written.append(name)
    return written


def _same_end(fh: io.BufferedReader, copy: Path, size: int) -> bool:
    """Whether the last bytes of ``copy`` (``size`` bytes long) are ``fh``'s at that place."""
    start = max(0, size - MIRROR_CHECK)
    fh.seek(start)
    with open(copy, "rb") as other:
        other.seek(start)
        return fh.read(size - start) == other.read(size - start)
