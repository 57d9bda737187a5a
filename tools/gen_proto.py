"""Regenerate (or, with --check, verify) the protobuf / gRPC Python code from ``proto/``.

The generated modules are committed under ``fedrl/v1/`` so an install needs no protoc; this
script is the one command that reproduces them (``python tools/gen_proto.py``), and the test
environment runs it with ``--check`` so stale generated code fails CI.
"""

from __future__ import annotations

import argparse
import filecmp
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = ROOT / "proto"
PROTOS = sorted(PROTO_ROOT.rglob("*.proto"))
SUFFIXES = ("_pb2.py", "_pb2.pyi", "_pb2_grpc.py")


def generate(out_dir: Path) -> list[Path]:
    """Run protoc (from grpcio-tools) on every .proto file, writing below ``out_dir``."""
    from grpc_tools import protoc  # imported here: only the generator needs grpcio-tools

    args = [
        "protoc",
        f"-I{PROTO_ROOT}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        *(str(p) for p in PROTOS),
    ]
    if protoc.main(args) != 0:
        raise SystemExit("protoc failed (see the messages above)")
    return sorted(p.relative_to(out_dir) for p in out_dir.rglob("*") if p.name.endswith(SUFFIXES))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="fail if committed code is stale")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        produced = generate(out)
        stale = [
            p
            for p in produced
            if not (ROOT / p).exists() or not filecmp.cmp(out / p, ROOT / p, shallow=False)
        ]
        if args.check:
            if stale:
                print("stale generated code:", *map(str, stale), file=sys.stderr)
                print("run: python tools/gen_proto.py", file=sys.stderr)
                return 1
            print(f"generated code is up to date ({len(produced)} files)")
            return 0
        for p in produced:
            (ROOT / p).parent.mkdir(parents=True, exist_ok=True)
            (ROOT / p).write_bytes((out / p).read_bytes())
        print(f"wrote {len(produced)} files ({len(stale)} changed)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
