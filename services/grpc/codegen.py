"""Regenerate the Python stubs of ``proto/himo/v1/himo.proto`` into ``services/grpc/_gen``.

    python -m services.grpc.codegen            # rewrite the committed stubs
    python -m services.grpc.codegen --check    # exit 1 when the committed stubs are stale

protoc is run with ``-I proto`` so the descriptor keeps its canonical name ``himo/v1/himo.proto``
(what reflection and grpcurl show). The generated ``himo_pb2_grpc.py`` then imports
``from himo.v1 import himo_pb2``, which would need ``_gen`` on ``sys.path``; instead that one line
is rewritten to a relative import, so the stubs are an ordinary sub-package
(``services.grpc._gen.himo.v1``) and no top-level ``himo`` package is ever importable.
tests/service/test_grpc.py regenerates into a temp dir and compares byte for byte.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
PROTO_ROOT = REPO / "proto"
PROTO_FILE = "himo/v1/himo.proto"
GEN_DIR = Path(__file__).resolve().parent / "_gen"
#: the generated files, relative to the output root
GENERATED = ("himo/v1/himo_pb2.py", "himo/v1/himo_pb2.pyi", "himo/v1/himo_pb2_grpc.py")

_ABS_IMPORT = "from himo.v1 import himo_pb2 as"
_REL_IMPORT = "from . import himo_pb2 as"


def generate(out_dir: Path) -> list[Path]:
    """Run protoc (grpcio-tools) into ``out_dir`` and fix the import; returns the written files."""
    from grpc_tools import protoc
    import grpc_tools

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    include = Path(grpc_tools.__file__).resolve().parent / "_proto"  # google/protobuf/*.proto
    args = ["grpc_tools.protoc", f"-I{PROTO_ROOT}", f"-I{include}", f"--python_out={out_dir}",
            f"--pyi_out={out_dir}", f"--grpc_python_out={out_dir}", PROTO_FILE]
    rc = protoc.main(args)
    if rc != 0:
        raise RuntimeError(f"protoc failed with exit status {rc}: {' '.join(args)}")
    grpc_file = out_dir / "himo/v1/himo_pb2_grpc.py"
    text = grpc_file.read_text()
    if _ABS_IMPORT not in text:
        raise RuntimeError(f"unexpected generated import in {grpc_file}; update services/grpc/codegen.py")
    grpc_file.write_text(text.replace(_ABS_IMPORT, _REL_IMPORT))
    return [out_dir / g for g in GENERATED]


def stale_files(committed: Path = GEN_DIR) -> list[str]:
    """Generated files that differ from (or are missing in) ``committed``."""
    with tempfile.TemporaryDirectory() as tmp:
        generate(Path(tmp))
        bad = []
        for rel in GENERATED:
            a, b = Path(tmp) / rel, Path(committed) / rel
            if not b.is_file() or a.read_bytes() != b.read_bytes():
                bad.append(rel)
        return bad


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only compare; exit 1 when stale")
    ns = ap.parse_args(argv)
    if ns.check:
        bad = stale_files()
        for rel in bad:
            print(f"stale: services/grpc/_gen/{rel}")
        return 1 if bad else 0
    for p in generate(GEN_DIR):
        print(f"wrote {p.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
