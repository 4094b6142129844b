"""Small hand-written C kernels, compiled once with the system C compiler and cached.

The hot loops that numpy would run as dozens of tiny array operations (the track's Taylor rows, LMPG's channel
QPs) are a few microseconds in C. Each kernel is built from its source with ``COMPILE_FLAGS`` and kept in
``planners.casadi_fast.cache_dir`` under a name that hashes source and flags, so a changed source rebuilds.
Without a compiler :func:`load_c_kernel` returns None and the caller uses its numpy path.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path


def load_c_kernel(name: str, source: str) -> ctypes.CDLL | None:
    """The shared library built from ``source`` (cached), or None if it cannot be built or loaded."""
    from planners.casadi_fast import COMPILE_FLAGS, cache_dir

    compiler = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if compiler is None:
        return None
    digest = hashlib.sha256((source + " ".join(COMPILE_FLAGS)).encode()).hexdigest()[:20]
    out = cache_dir() / f"{name}_{digest}.so"
    try:
        if not out.exists():
            out.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
                src = Path(tmp) / f"{name}.c"
                src.write_text(source)
                lib = Path(tmp) / out.name
                subprocess.run([compiler, *COMPILE_FLAGS, str(src), "-o", str(lib), "-lm"], check=True,
                               capture_output=True)
                os.replace(lib, out)  # atomic: a concurrent build never sees half a library
        return ctypes.CDLL(str(out))
    except (OSError, subprocess.CalledProcessError):
        return None


@functools.cache
def c_function(name: str, source: str, symbol: str, argtypes: tuple, restype):
    """Function ``symbol`` of the kernel built from ``source`` (:func:`load_c_kernel`), its ctypes signature set,
    or None without a compiler; built and bound once per process."""
    lib = load_c_kernel(name, source)
    if lib is None:
        return None
    fn = getattr(lib, symbol)
    fn.argtypes = list(argtypes)
    fn.restype = restype
    return fn
