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
    ``exclude``; missing paths are skipped."""
    for rel in paths:
        top = root / rel
        if top.is_file():
            found = [top]
        elif top.is_dir():
            found = sorted(p for p in top.rglob("*") if p.is_file() and not p.is_symlink())
        else:
            found = []
        for path in found:
            name = path.relative_to(root).as_posix()
            if name not in exclude:
                yield name


def pack(root: Path, paths: Iterable[str], exclude: Collection[str] = ()) -> bytes:
    """A tar of the files at or under ``paths`` (relative to ``root``), without ``exclude``."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for name in _files(root, paths, exclude):
            tar.add(root / name, arcname=name, recursive=False)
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
