"""Finds and imports the generated blurr.v1 modules (messages and gRPC stubs).

The build generates ``blurr/v1/policy_service_pb2.py`` and ``policy_service_pb2_grpc.py`` (CMake
target ``blurr_proto_python``, part of the default build) under ``<build>/python``. They are looked
up, in order, in:

1. ``$BLURR_PYTHON_GEN_DIR`` (the directory holding ``blurr/v1/``), when set;
2. ``$BLURR_BUILD_DIR/python``, when ``BLURR_BUILD_DIR`` is set;
3. ``<repo>/build/python`` (the default build directory of ``scripts/build``);
4. wherever ``import blurr.v1`` already works (e.g. a ``PYTHONPATH`` you set).
"""

import importlib
import os
import sys

_REPO_ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", ".."))


def _candidate_dirs():
    gen = os.environ.get("BLURR_PYTHON_GEN_DIR")
    if gen:
        yield gen
    build = os.environ.get("BLURR_BUILD_DIR")
    if build:
        yield os.path.join(build, "python")
    yield os.path.join(_REPO_ROOT, "build", "python")


def _load():
    for d in _candidate_dirs():
        if os.path.isfile(os.path.join(d, "blurr", "v1", "policy_service_pb2.py")):
            if d not in sys.path:
                sys.path.insert(0, d)
            break
    try:
        pb2 = importlib.import_module("blurr.v1.policy_service_pb2")
        pb2_grpc = importlib.import_module("blurr.v1.policy_service_pb2_grpc")
    except ImportError as e:
        searched = ", ".join(_candidate_dirs())
        raise ImportError(
            "blurr_client: cannot import the generated blurr.v1 modules "
            f"({e}). Build the CMake target blurr_proto_python (any full build does) and point "
            "BLURR_PYTHON_GEN_DIR at <build>/python, or BLURR_BUILD_DIR at the build directory. "
            f"Searched: {searched}. Use Debian's /usr/bin/python3 with python3-grpcio and "
            "python3-protobuf installed."
        ) from e
    return pb2, pb2_grpc


pb2, pb2_grpc = _load()
