"""Generate the Python gRPC stubs from protos/ into services/common/pb/.

protoc writes absolute imports (`import common_pb2`); they are rewritten to relative ones so
the stubs live inside this package instead of on sys.path's top level.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

PROJECT_ROOT = Path(__file__).resolve().parents[2]
PROTO_DIR = PROJECT_ROOT / "protos"
OUT_DIR = Path(__file__).resolve().parent / "pb"
_ABS_IMPORT = re.compile(r"^import (\w+_pb2) as (\w+)$", re.MULTILINE)


def generate(proto_dir: Path = PROTO_DIR, out_dir: Path = OUT_DIR) -> list[Path]:
    import grpc_tools
    from grpc_tools import protoc

    protos = sorted(proto_dir.glob("*.proto"))
    if not protos:
        raise FileNotFoundError(f"no .proto files in {proto_dir}")
    include = Path(grpc_tools.__file__).parent / "_proto"
    args = [
        "grpc_tools.protoc",
        f"-I{proto_dir}",
        f"-I{include}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        *map(str, protos),
    ]
    if protoc.main(args) != 0:
        raise RuntimeError("protoc failed on " + " ".join(p.name for p in protos))
    written = []
    for path in sorted(out_dir.glob("*_pb2*.py*")):
        text = path.read_text()
        fixed = _ABS_IMPORT.sub(r"from . import \1 as \2", text)
        if path.suffix == ".pyi":
            fixed = re.sub(r"^import (\w+_pb2)$", r"from . import \1", fixed, flags=re.MULTILINE)
        if fixed != text:
            path.write_text(fixed)
        written.append(path)
    return written


if __name__ == "__main__":
    files = generate()
    print(f"generated {len(files)} files in {OUT_DIR}", file=sys.stderr)
