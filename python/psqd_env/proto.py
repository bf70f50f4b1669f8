"""The Python stubs of `psqd.v1.EnvServer`, generated from the repository's proto on first use.

Nothing generated is checked in: `load()` runs `grpc_tools.protoc` (the grpcio-tools package) on
`proto/psqd/v1/env.proto` into a cache directory named after the hash of the proto and of the
grpcio-tools and protobuf versions, then imports the stubs from there. Later imports reuse the
cache; a changed proto or toolchain gets a directory of its own.

The proto is found relative to this package (`../../proto`); set `PSQD_PROTO_DIR` to the
directory that holds `psqd/v1/env.proto` to use another. The cache lives under
`psqd` in the user's cache directory (`$XDG_CACHE_HOME`, else `.cache` in the home directory), or
in the system temp dir when that cannot be written; `PSQD_STUB_CACHE` names another.
"""

import hashlib
import importlib
import os
import sys
import tempfile
from pathlib import Path

PROTO = Path("psqd") / "v1" / "env.proto"

_loaded = None


class ProtoError(RuntimeError):
    """The stubs cannot be found or generated."""


def proto_root():
    """The directory holding `psqd/v1/env.proto`."""
    override = os.environ.get("PSQD_PROTO_DIR")
    root = Path(override) if override else Path(__file__).resolve().parent.parent.parent / "proto"
    if not (root / PROTO).is_file():
        where = "PSQD_PROTO_DIR" if override else "the repository"
        raise ProtoError(f"{root / PROTO} not found (from {where}); set PSQD_PROTO_DIR to the directory holding {PROTO}")
    return root


def _cache_bases():
    override = os.environ.get("PSQD_STUB_CACHE")
    if override:
        return [Path(override)]
    xdg = os.environ.get("XDG_CACHE_HOME")
    home = Path(xdg) if xdg else Path.home() / ".cache"
    return [home / "psqd", Path(tempfile.gettempdir()) / f"psqd-{os.getuid()}"]


def _generate(root, out):
    """Runs protoc into a fresh directory beside `out`, then renames it into place."""
    try:
        from grpc_tools import protoc
    except ImportError as e:
        raise ProtoError(f"cannot import grpc_tools ({e}): pip install grpcio-tools") from e
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=out.name + ".", dir=out.parent))
    include = str(Path(protoc.__file__).resolve().parent / "_proto")
    status = protoc.main(
        [
            "grpc_tools.protoc",
            f"-I{root}",
            f"-I{include}",
            f"--python_out={work}",
            f"--grpc_python_out={work}",
            str(PROTO),
        ]
    )
    if status != 0:
        raise ProtoError(f"grpc_tools.protoc failed on {root / PROTO} (exit {status})")
    try:
        work.rename(out)
    except OSError:
        # Another process generated the same stubs first; theirs are identical.
        if not (out / "psqd" / "v1" / "env_pb2_grpc.py").is_file():
            raise
        import shutil

        shutil.rmtree(work, ignore_errors=True)


def stub_dir():
    """The directory holding the generated `psqd/v1/env_pb2*.py`, generating them if needed."""
    import google.protobuf

    try:
        import grpc_tools

        tools = getattr(grpc_tools, "__version__", None)
        if tools is None:
            from importlib.metadata import version

            tools = version("grpcio-tools")
    except ImportError as e:
        raise ProtoError(f"cannot import grpc_tools ({e}): pip install grpcio-tools") from e
    root = proto_root()
    h = hashlib.sha256((root / PROTO).read_bytes())
    h.update(f"\0{tools}\0{google.protobuf.__version__}".encode())
    name = "stubs-" + h.hexdigest()[:16]
    errors = []
    for base in _cache_bases():
        out = base / name
        if (out / "psqd" / "v1" / "env_pb2_grpc.py").is_file():
            return out
        try:
            _generate(root, out)
            return out
        except OSError as e:
            errors.append(f"{base}: {e}")
    raise ProtoError("cannot write the generated stubs: " + "; ".join(errors))


def load():
    """The modules `(env_pb2, env_pb2_grpc)`."""
    global _loaded
    if _loaded is None:
        out = str(stub_dir())
        if out not in sys.path:
            sys.path.insert(0, out)
        pb2 = importlib.import_module("psqd.v1.env_pb2")
        pb2_grpc = importlib.import_module("psqd.v1.env_pb2_grpc")
        _loaded = (pb2, pb2_grpc)
    return _loaded
