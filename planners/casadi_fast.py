"""Fast numeric calls of CasADi functions, and C code generation with an on-disk cache.

A plain Python call of a CasADi ``Function`` costs ~0.2 ms plus conversions (design.md §10);
:class:`FastFunction` binds preallocated numpy buffers to the function's buffer API (~20 us a call).

:func:`compile_function` generates C for a function, compiles it once with the system C compiler into a
shared library cached under :func:`cache_dir`, keyed by a hash of the function, the CasADi version and the
compiler flags, and loads it with ``casadi.external``. Generated code matches the SX virtual machine to
rounding and runs 2-4x faster.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

COMPILE_FLAGS = ("-O2", "-fPIC", "-shared", "-march=x86-64", "-fno-math-errno")


def cache_dir() -> Path:
    """Where compiled functions are kept: ``$RACING_CACHE_DIR``, else ``~/.cache/racing-stack``."""
    root = os.environ.get("RACING_CACHE_DIR")
    path = Path(root) if root else Path.home() / ".cache" / "racing-stack"
    return path / "casadi"


def compile_function(fn: ca.Function, flags: tuple[str, ...] = COMPILE_FLAGS) -> ca.Function:
    """``fn`` as compiled C, built once per (function, CasADi version, flags) and cached on disk.

    Falls back to ``fn`` itself (the SX virtual machine) when no C compiler is available, so that the
    stack still runs, slower, on a machine without one.
    """
    compiler = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if compiler is None:
        return fn
    key = hashlib.sha256()
    key.update(fn.serialize().encode())
    key.update(ca.__version__.encode())
    key.update(" ".join(flags).encode())
    digest = key.hexdigest()[:20]
    out = cache_dir() / f"{fn.name()}_{digest}.so"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
            src = f"{fn.name()}_{digest}.c"
            gen = ca.CodeGenerator(src, {"with_header": False})
            gen.add(fn)
            gen.generate(tmp + os.sep)
            lib = Path(tmp) / out.name
            subprocess.run([compiler, *flags, str(Path(tmp) / src), "-o", str(lib), "-lm"], check=True,
                           capture_output=True)
            os.replace(lib, out)  # atomic: concurrent builders never see a half-written library
    return ca.external(fn.name(), str(out))


class FastFunction:
    """Call a CasADi function on numpy arrays through preallocated buffers.

    Inputs and outputs are dense. An input or output of CasADi shape ``(rows, cols)`` is exchanged as a
    C-ordered numpy array of shape ``(cols, rows)`` (CasADi is column-major), so a trajectory of ``K``
    states is passed as the usual ``(K, 11)`` array for an ``11 x K`` input. Outputs are returned as views of
    internal buffers, overwritten by the next call: copy what you keep.
    """

    def __init__(self, fn: ca.Function):
        self.fn = fn
        self._buf, self._run = fn.buffer()
        self._in = []
        for i in range(fn.n_in()):
            sp = fn.sparsity_in(i)
            if not sp.is_dense():
                raise ValueError(f"input {fn.name_in(i)} of {fn.name()} must be dense")
            arr = np.zeros((sp.size2(), sp.size1()))
            self._buf.set_arg(i, memoryview(arr))
            self._in.append(arr)
        self._out = []
        for i in range(fn.n_out()):
            sp = fn.sparsity_out(i)
            if not sp.is_dense():
                raise ValueError(f"output {fn.name_out(i)} of {fn.name()} must be dense")
            arr = np.zeros((sp.size2(), sp.size1()))
            self._buf.set_res(i, memoryview(arr))
            self._out.append(arr)

    def __call__(self, *args: np.ndarray) -> tuple[np.ndarray, ...]:
        if len(args) != len(self._in):
            raise TypeError(f"{self.fn.name()} takes {len(self._in)} inputs, got {len(args)}")
        for dst, src in zip(self._in, args, strict=True):
            dst.reshape(-1)[:] = np.ravel(src)
        self._run()
        return tuple(self._out)


def densify(fn: ca.Function) -> ca.Function:
    """The same function with every output made dense (needed by :class:`FastFunction`)."""
    sym_in = fn.mx_in()
    outs = [ca.densify(o) for o in fn(*sym_in)]
    return ca.Function(fn.name(), sym_in, outs, fn.name_in(), fn.name_out())
