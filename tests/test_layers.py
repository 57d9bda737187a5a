"""The layering rule (CONTRIBUTING.md, docs/ARCHITECTURE.md), checked on every import.

``fedrl`` is the leaf everybody may use; the server uses only it; the robot side uses it and
the bridges; the bridges use only ``fedrl``'s option helpers; ``fedsim`` sits on top of both
sides (and of the bridges: it starts stand-in robots for ``--bridge ros2``). Only each side's
transport (and ``fedrl.wire``) touches the generated protobuf code; the server's transport is
two modules: ``fedserver.transport`` (serving) and ``fedserver.uplink`` (a site server calling
its upstream).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("fedrl", "fedserver", "fedclient", "bridges", "fedsim")
MAY_IMPORT = {
    "fedrl": {"fedrl"},
    "fedserver": {"fedrl", "fedserver"},
    "bridges": {"fedrl", "bridges"},
    "fedclient": {"fedrl", "bridges", "fedclient"},
    "fedsim": {"fedrl", "fedserver", "fedclient", "bridges", "fedsim"},
}
GENERATED_CODE_USERS = {
    "fedrl/wire.py",
    "fedserver/transport.py",
    "fedserver/uplink.py",  # a site server's client side, toward its upstream
    "fedclient/transport.py",
}


def _imports(path: Path) -> set[str]:
    """The modules ``path`` imports (absolute names; the code base has no relative imports)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            assert node.level == 0, f"{path}: relative import"
            out.add(node.module)
            out |= {f"{node.module}.{alias.name}" for alias in node.names}
    return out


def _sources(package: str) -> list[Path]:
    return sorted(p for p in (ROOT / package).rglob("*.py") if "v1" not in p.parts)


@pytest.mark.parametrize("package", OURS)
def test_each_package_imports_only_the_layers_below_it(package: str) -> None:
    wrong = {
        str(path.relative_to(ROOT)): sorted(
            m
            for m in _imports(path)
            if m.split(".")[0] in OURS and m.split(".")[0] not in MAY_IMPORT[package]
        )
        for path in _sources(package)
    }
    assert {path: mods for path, mods in wrong.items() if mods} == {}


def test_bridges_use_nothing_of_fedrl_but_its_option_helpers() -> None:
    for path in _sources("bridges"):
        for module in _imports(path):
            if module.split(".")[0] == "fedrl":
                assert module.startswith("fedrl.options"), f"{path}: {module}"


def test_only_the_transports_import_the_generated_code() -> None:
    users = {
        str(path.relative_to(ROOT))
        for package in OURS
        for path in _sources(package)
        if any(m.startswith("fedrl.v1") for m in _imports(path))
    }
    assert users == GENERATED_CODE_USERS
