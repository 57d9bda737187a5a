"""Fixtures of the Ray backend's tests: a two-node Ray cluster in a namespace of its own
(``ray_rig``), shared by a module's tests."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from ray_rig import Cluster, Namespace, namespaces_work


@pytest.fixture(scope="module")
def ray_root() -> Iterator[Path]:
    """A short temporary directory (Ray's socket paths must stay short)."""
    pytest.importorskip("ray")
    if not namespaces_work():
        pytest.skip("needs unshare and nsenter (root) for a private network namespace")
    root = Path(tempfile.mkdtemp(prefix="fedrl-ray-"))
    try:
        yield root
    finally:
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(scope="module")
def ray_cluster(ray_root: Path) -> Iterator[Cluster]:
    """One two-node cluster shared by a module's tests; stopped whatever happens."""
    ns = Namespace(ray_root)
    try:
        cluster = Cluster(ns, ray_root)
        try:
            yield cluster
        finally:
            cluster.stop()
    finally:
        ns.close()
