"""Builds the native step's C++ source into a shared library at first use, and loads it.

Why at first use and not at install: the wheel stays pure Python (``pip install`` needs no
compiler), and a machine without one still trains, on the torch step (the clean fallback of
:mod:`dcm_torchrl.native.step`). ``compile=true`` needs the same compiler for inductor's
kernels, so a machine that compiles one compiles the other.

The library is cached by the hash of its source, its flags and the compiler's path under
``$DCM_TORCHRL_CACHE`` (default ``~/.cache/dcm_torchrl``), built into a temporary file in
that directory and renamed into place, so that two processes building at once, or a build
killed half-way, never leave a half-written library where a loader looks.

Flags: ``-O3 -fopenmp``, and ``-ffp-contract=off`` because a fused multiply-add rounds once
where eager torch rounds twice (the native step matches the eager one bit for bit,
tests/test_native.py). No ``-march=native``: the cache may sit on a shared home directory
read by different CPUs.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

SOURCE = Path(__file__).with_name("moving_target_step.cpp")
#: The files SOURCE includes (the vector walks): part of the cache key too.
HEADERS = (Path(__file__).with_name("vector_walk.h"),)
FLAGS = ("-O3", "-fopenmp", "-fPIC", "-shared", "-std=c++17", "-ffp-contract=off", "-fno-fast-math")
COMPILERS = ("c++", "g++", "clang++")


class NativeUnavailable(RuntimeError):
    """The native step cannot be built or loaded here (the message says why)."""


def compiler() -> str:
    """The C++ compiler: ``$CXX``, else the first of :data:`COMPILERS` on the PATH."""
    chosen = os.environ.get("CXX") or next(filter(shutil.which, COMPILERS), None)
    path = shutil.which(chosen) if chosen else None
    if path is None:
        raise NativeUnavailable(
            f"no C++ compiler found (CXX={os.environ.get('CXX')!r}, none of {COMPILERS} on PATH)"
        )
    return path


def cache_dir() -> Path:
    root = os.environ.get("DCM_TORCHRL_CACHE") or Path.home() / ".cache" / "dcm_torchrl"
    return Path(root) / "native"


def library_path(cxx: str) -> Path:
    digest = hashlib.sha256()
    sources = (SOURCE, *HEADERS)
    for part in (*(f.read_bytes() for f in sources), " ".join(FLAGS).encode(), cxx.encode()):
        digest.update(part)
    return cache_dir() / f"moving_target_step-{digest.hexdigest()[:16]}.so"


def build() -> Path:
    """The library's path, compiled first if it is not cached yet."""
    cxx = compiler()
    path = library_path(cxx)
    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, partial = tempfile.mkstemp(prefix=path.stem, suffix=".so.part", dir=path.parent)
    os.close(fd)
    try:
        result = subprocess.run(
            [cxx, *FLAGS, str(SOURCE), "-o", partial], capture_output=True, text=True
        )
        if result.returncode != 0:
            raise NativeUnavailable(
                f"{cxx} could not build {SOURCE.name}:\n{result.stderr.strip()[-2000:]}"
            )
        os.replace(partial, path)  # atomic: a loader sees no library or a whole one
    finally:
        if os.path.exists(partial):
            os.unlink(partial)
    return path


_LIBRARY: ctypes.CDLL | None = None


def load() -> ctypes.CDLL:
    """The loaded library (built if needed), once per process."""
    global _LIBRARY
    if _LIBRARY is None:
        try:
            library = ctypes.CDLL(str(build()))
        except OSError as error:
            raise NativeUnavailable(f"the native step's library did not load: {error}") from error
        library.dcm_native_max_robots.restype = ctypes.c_int64
        library.dcm_native_threads.restype = ctypes.c_int64
        library.dcm_native_vector_bits.restype = ctypes.c_int64
        library.dcm_native_moving_target_step.restype = ctypes.c_int64
        _LIBRARY = library
    return _LIBRARY
