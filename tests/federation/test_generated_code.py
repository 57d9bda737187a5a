"""The committed protobuf code is exactly what tools/gen_proto.py produces from proto/."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _gen_proto_module() -> object:
    spec = importlib.util.spec_from_file_location("gen_proto", ROOT / "tools" / "gen_proto.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_generated_code_is_up_to_date() -> None:
    gen = _gen_proto_module()
    assert gen.main(["--check"]) == 0  # type: ignore[attr-defined]


def test_check_fails_when_the_proto_changes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Prepare: a copy of the repo's proto/ and generated code, with one comment edited
    gen = _gen_proto_module()
    shutil.copytree(ROOT / "proto", tmp_path / "proto")
    shutil.copytree(ROOT / "fedrl", tmp_path / "fedrl")
    proto = tmp_path / "proto" / "fedrl" / "v1" / "federation.proto"
    proto.write_text(
        proto.read_text().replace(
            "message LeaveResponse {}", "message LeaveResponse { string note = 1; }"
        )
    )
    monkeypatch.setattr(gen, "ROOT", tmp_path)
    monkeypatch.setattr(gen, "PROTO_ROOT", tmp_path / "proto")
    monkeypatch.setattr(gen, "PROTOS", [proto])
    # Execute / Assert
    assert gen.main(["--check"]) == 1  # type: ignore[attr-defined]
    assert gen.main([]) == 0  # type: ignore[attr-defined]  # regenerates...
    assert gen.main(["--check"]) == 0  # type: ignore[attr-defined]  # ...and is then current
