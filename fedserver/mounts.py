"""What file system holds the state directory, and whether its pages are small.

An update is written to its own file as it arrives, and its arrays are mapped from that file
(:mod:`fedserver.store`), so the server touches every page of every update twice. On this
machine's Linux 6.18 ext4 keeps a file's page cache in large folios, but a tmpfs mounted
with the default ``huge=never`` keeps it in 4 KiB pages. Measured here (2026-12-18,
``bench/bench_machine.py --files``, a 40 MiB file in 1 MiB writes), on ``/dev/shm`` / ext4 /
a tmpfs mounted with ``huge=within_size``: written new 20-23 / 10 / 3.5 ms, overwritten
10-12 / 3.3-4.6 / 3.2 ms, mapped and read once 9-11 / 3 / 3 ms. So a tmpfs state dir, chosen
for speed, was the slowest of the three until mounted with huge pages (BENCHMARKS.md, "A
tmpfs state dir in huge pages"): a 40 MB upload's server CPU fell from ~72 to ~50 ms.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from pathlib import Path

MOUNTS = Path("/proc/mounts")


@dataclass(frozen=True)
class Mount:
    """The mount that holds a path."""

    point: str
    fs_type: str
    options: tuple[str, ...]

    @property
    def huge(self) -> str:
        """A tmpfs's ``huge=`` option (``never`` when not given, the kernel's default);
        ``""`` for other file systems."""
        if self.fs_type != "tmpfs":
            return ""
        return next((o[5:] for o in self.options if o.startswith("huge=")), "never")

    @property
    def small_pages(self) -> bool:
        """A tmpfs that keeps its files in 4 KiB pages (``huge=never`` or ``deny``)."""
        return self.huge in ("never", "deny")

    def describe(self) -> str:
        """``tmpfs at /dev/shm, huge=never`` or ``ext4 at /``."""
        huge = f", huge={self.huge}" if self.huge else ""
        return f"{self.fs_type} at {self.point}{huge}"


def mount_of(path: str | os.PathLike[str], table: str | None = None) -> Mount | None:
    """The mount that holds ``path`` (the longest mount point above its real path), from
    ``table`` (``/proc/mounts``' text; read from there by default). ``None`` if the table
    cannot be read or names no mount above it (not Linux)."""
    if table is None:
        try:
            table = MOUNTS.read_text()
        except OSError:
            return None
    real = os.path.realpath(path)
    found: Mount | None = None
    for line in table.splitlines():
        fields = line.split()
        if len(fields) < 4:
            continue
        point = _unescape(fields[1])
        inside = real == point or real.startswith(point.rstrip("/") + "/")
        # (a later line for the same point is a mount on top of the earlier one)
        if inside and (found is None or len(point) >= len(found.point)):
            found = Mount(point, fields[2], tuple(fields[3].split(",")))
    return found


def _unescape(field: str) -> str:
    """A /proc/mounts field with its octal escapes (``\\040`` for a space) decoded."""
    if "\\" not in field:
        return field
    with contextlib.suppress(ValueError, UnicodeDecodeError):
        return field.encode().decode("unicode_escape").encode("latin-1").decode()
    return field
