"""The state directory's mount: a tmpfs in 4 KiB pages is found and named at start.

Such a tmpfs (the default ``huge=never``, as ``/dev/shm``) made every update's file slower
to write and read than on ext4 (fedserver.mounts); the server says so when it starts."""

from __future__ import annotations

import tempfile
import uuid
from pathlib import Path

import pytest

from fedserver.auth import CredentialDB
from fedserver.mounts import MOUNTS, mount_of
from fedserver.process import ServerProcess

TABLE = """\
/dev/vda / ext4 rw,relatime,discard 0 0
proc /proc proc rw,nosuid,nodev,noexec,relatime 0 0
tmpfs /dev/shm tmpfs rw,relatime,size=24683532k 0 0
tmpfs /srv/fed tmpfs rw,relatime,size=8388608k,huge=within_size 0 0
tmpfs /srv/fedold tmpfs rw,relatime,huge=deny 0 0
/dev/vdb /srv/fed/disk xfs rw,relatime 0 0
tmpfs /srv/with\\040space tmpfs rw,huge=always 0 0
tmpfs /srv/stacked tmpfs rw 0 0
tmpfs /srv/stacked tmpfs rw,huge=within_size 0 0
"""


@pytest.mark.parametrize(
    ("path", "point", "fs_type", "huge", "small"),
    [
        ("/dev/shm/state", "/dev/shm", "tmpfs", "never", True),  # no huge= option: never
        ("/dev/shm", "/dev/shm", "tmpfs", "never", True),
        ("/srv/fed/state", "/srv/fed", "tmpfs", "within_size", False),
        ("/srv/fedold/state", "/srv/fedold", "tmpfs", "deny", True),  # not /srv/fed's
        ("/srv/fed/disk/state", "/srv/fed/disk", "xfs", "", False),  # the longest point
        ("/srv/with space/s", "/srv/with space", "tmpfs", "always", False),  # \040 decoded
        ("/srv/stacked/s", "/srv/stacked", "tmpfs", "within_size", False),  # the top mount
        ("/home/robot/state", "/", "ext4", "", False),
    ],
)
def test_the_mount_holding_a_path(
    path: str, point: str, fs_type: str, huge: str, small: bool
) -> None:
    mount = mount_of(path, TABLE)
    assert mount is not None
    assert (mount.point, mount.fs_type, mount.huge, mount.small_pages) == (
        point,
        fs_type,
        huge,
        small,
    )


def test_descriptions_and_an_empty_table() -> None:
    shm, root = mount_of("/dev/shm/x", TABLE), mount_of("/var/x", TABLE)
    assert shm is not None and shm.describe() == "tmpfs at /dev/shm, huge=never"
    assert root is not None and root.describe() == "ext4 at /"
    assert mount_of("/var/x", "") is None
    assert mount_of("/var/x", "garbage\n\n") is None


def test_this_machines_mounts_are_read(tmp_path: Path) -> None:
    if not MOUNTS.exists():
        pytest.skip("no /proc/mounts (not Linux)")
    mount = mount_of(tmp_path)
    assert mount is not None and tmp_path.resolve().is_relative_to(mount.point)
    shm = mount_of("/dev/shm")
    if shm is None or shm.point != "/dev/shm":
        pytest.skip("/dev/shm is not a mount here")
    assert shm.fs_type == "tmpfs"


def _start_log(state_dir: Path, work: Path) -> str:
    """What a real fedserver logs up to serving, with its state dir at ``state_dir``."""
    CredentialDB(state_dir).close()
    server = ServerProcess(
        ["--listen", "127.0.0.1:0", "--rounds", "1", "--min-clients", "1",
         "--state-dir", str(state_dir)],
        log=work / "server.log", port_file=work / "port",
    )  # fmt: skip
    try:
        server.start()
    finally:
        server.terminate()
    return (work / "server.log").read_text()


def test_the_server_names_a_state_dir_on_a_tmpfs_in_small_pages(tmp_path: Path) -> None:
    shm = mount_of("/dev/shm")
    if shm is None or not shm.small_pages or shm.point != "/dev/shm":
        pytest.skip("no /dev/shm tmpfs in 4 KiB pages here")
    with tempfile.TemporaryDirectory(dir="/dev/shm", prefix=f"fedrl-{uuid.uuid4().hex[:6]}-") as d:
        log = _start_log(Path(d) / "state", tmp_path)
    assert "state_dir_small_pages" in log and "tmpfs at /dev/shm, huge=never" in log, log
    on_disk = mount_of(tmp_path)
    if on_disk is None or on_disk.small_pages:
        pytest.skip(f"the test's own directory is on {on_disk}: no control")
    (tmp_path / "again").mkdir()
    log = _start_log(tmp_path / "state", tmp_path / "again")
    assert "serving" in log and "state_dir_small_pages" not in log, log
