#!/usr/bin/env python3
"""Regenerate the committed gRPC/protobuf stubs of the Python client.

Runs ``grpc_tools.protoc`` on ``../../proto`` (relative to ``client/python``) and writes
``reward_pb2.py``, ``reward_pb2.pyi`` and ``reward_pb2_grpc.py`` under
``adapt2reward_client/_proto/adapt2reward/v1/``. The proto is compiled with the proto root as
include path, so the descriptor keeps its canonical name ``adapt2reward/v1/reward.proto``; the
one absolute import that protoc writes into the gRPC module (``from adapt2reward.v1 import
reward_pb2``) is rewritten into a package-qualified import so the stubs work inside the package.

Usage (from anywhere)::

    python client/python/scripts/gen_stubs.py            # regenerate in place
    python client/python/scripts/gen_stubs.py --out DIR  # generate into DIR instead
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from importlib import resources
from pathlib import Path

PYTHON_ROOT = Path(__file__).resolve().parent.parent
PROTO_ROOT = (PYTHON_ROOT / ".." / ".." / "proto").resolve()
PROTO_FILES = ("adapt2reward/v1/reward.proto",)
# Where the generated tree is rooted inside the package, and its dotted name.
DEFAULT_OUT = PYTHON_ROOT / "adapt2reward_client" / "_proto"
PACKAGE_PREFIX = "adapt2reward_client._proto"

# The files produced for each proto, relative to the output root.
GENERATED_FILES = (
    "adapt2reward/v1/reward_pb2.py",
    "adapt2reward/v1/reward_pb2.pyi",
    "adapt2reward/v1/reward_pb2_grpc.py",
)
# Package markers written next to the generated files.
INIT_FILES = (
    "__init__.py",
    "adapt2reward/__init__.py",
    "adapt2reward/v1/__init__.py",
)
INIT_TEXT = "# Generated package marker (scripts/gen_stubs.py). Do not edit.\n"

_IMPORT_RE = re.compile(r"^from adapt2reward(\.[\w.]+)? import ", re.MULTILINE)


def _fix_imports(text: str) -> str:
    """Rewrite ``from adapt2reward.v1 import x`` into ``from <pkg>.adapt2reward.v1 import x``."""
    return _IMPORT_RE.sub(
        lambda m: f"from {PACKAGE_PREFIX}.adapt2reward{m.group(1) or ''} import ", text
    )


def generate(out_root: Path) -> list[Path]:
    """Generate the stubs into ``out_root`` and return the paths written (generated + markers)."""
    out_root.mkdir(parents=True, exist_ok=True)
    well_known = resources.files("grpc_tools") / "_proto"
    with tempfile.TemporaryDirectory(prefix="a2r-stubs-") as tmp:
        cmd = [
            sys.executable,
            "-m",
            "grpc_tools.protoc",
            f"--proto_path={PROTO_ROOT}",
            f"--proto_path={well_known}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            *PROTO_FILES,
        ]
        result = subprocess.run(cmd, cwd=PROTO_ROOT, capture_output=True, text=True)
        if result.returncode != 0:
            raise RuntimeError(
                f"protoc failed (exit {result.returncode}):\n{result.stderr}{result.stdout}"
            )
        written: list[Path] = []
        for rel in GENERATED_FILES:
            src = Path(tmp) / rel
            if not src.is_file():
                raise RuntimeError(f"protoc did not produce {rel}")
            text = _fix_imports(src.read_text(encoding="utf-8"))
            dst = out_root / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(text.encode("utf-8"))
            written.append(dst)
    for rel in INIT_FILES:
        dst = out_root / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(INIT_TEXT.encode("utf-8"))
        written.append(dst)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--out",
        type=Path,
        default=DEFAULT_OUT,
        help=f"output root (default: {DEFAULT_OUT.relative_to(PYTHON_ROOT)})",
    )
    args = parser.parse_args(argv)
    for path in generate(args.out):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
