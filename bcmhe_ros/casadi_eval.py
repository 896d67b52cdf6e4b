"""Calling CasADi Functions from numpy without per-call conversion cost.

Passing numpy arrays to ``Function.__call__`` converts every input to a DM element by element,
which costs more than evaluating our small functions (measured: 0.47 ms of a 0.82 ms call with
4.6k input doubles). ``Function.buffer()`` evaluates on caller-owned contiguous buffers
instead. ``BufferedFunction`` keeps one set of bound buffers per thread, so worker threads
can evaluate the same function concurrently (CasADi releases the GIL while it evaluates).
"""
from __future__ import annotations

import threading

import casadi as ca
import numpy as np


class BufferedFunction:
    """A CasADi Function evaluated on numpy arrays through per-thread FunctionBuffers."""

    def __init__(self, function: ca.Function):
        for i in range(function.n_out()):
            if not function.sparsity_out(i).is_dense():
                raise ValueError(f"{function.name()}: output {i} must be dense")
        for i in range(function.n_in()):
            if not function.sparsity_in(i).is_dense():
                raise ValueError(f"{function.name()}: input {i} must be dense")
        self.function = function
        self._shapes_out = [function.size_out(i) for i in range(function.n_out())]
        self._local = threading.local()

    def _slot(self):
        slot = getattr(self._local, "slot", None)
        if slot is None:
            f = self.function
            buf, evaluate = f.buffer()
            ins = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
            outs = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
            for i, a in enumerate(ins):
                buf.set_arg(i, memoryview(a))
            for i, a in enumerate(outs):
                buf.set_res(i, memoryview(a))
            slot = self._local.slot = (buf, evaluate, ins, outs)
        return slot

    def __call__(self, *args):
        """Evaluate; returns a list of numpy arrays shaped like the outputs."""
        buf, evaluate, ins, outs = self._slot()
        if len(args) != len(ins):
            raise TypeError(f"{self.function.name()} takes {len(ins)} inputs, got {len(args)}")
        for dst, a in zip(ins, args):
            a = np.asarray(a, dtype=float)
            if a.size != dst.size:
                raise ValueError(f"{self.function.name()}: input of {a.size} values, expected {dst.size}")
            dst[:] = a.ravel(order="F")
        evaluate()
        if buf.ret() != 0:
            raise RuntimeError(f"{self.function.name()}: evaluation failed (code {buf.ret()})")
        return [o.reshape(shape, order="F").copy() for o, shape in zip(outs, self._shapes_out)]


# --- compiled functions -----------------------------------------------------------------------
CC_FLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")
"""Flags of the C compiler. -ffp-contract=off: no fused multiply-add, so the compiled code
rounds like the CasADi virtual machine and does not depend on the CPU's FMA support."""


def cache_dir() -> str:
    """Where compiled functions are kept: $BCMHE_CACHE_DIR, else ~/.cache/bcmhe_ros."""
    import os

    return os.environ.get("BCMHE_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "bcmhe_ros")


def compiled(function: ca.Function, enabled: bool = True) -> ca.Function:
    """`function` as C code compiled by the system C compiler and loaded back (``external``).

    The shared object is cached under ``cache_dir()`` by a hash of the function, the CasADi
    version and the flags, so it is compiled once per machine. Returns `function` itself when
    disabled or when no C compiler works (the virtual machine then evaluates it, slower).
    """
    import hashlib
    import os
    import shutil
    import subprocess
    import tempfile

    if not enabled:
        return function
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if not cc:
        return function
    key = hashlib.sha256((function.serialize() + ca.__version__ + " ".join(CC_FLAGS) + cc)
                         .encode()).hexdigest()[:20]
    name = function.name()
    directory = cache_dir()
    so = os.path.join(directory, f"{name}_{key}.so")
    if not os.path.exists(so):
        try:
            os.makedirs(directory, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=directory) as tmp:
                cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
                cg.add(function)
                cg.generate(tmp + os.sep)
                out = os.path.join(tmp, f"{name}.so")
                subprocess.run([cc, *CC_FLAGS, os.path.join(tmp, f"{name}.c"), "-o", out, "-lm"],
                               check=True, capture_output=True, timeout=300)
                os.replace(out, so)      # atomic: concurrent processes never see half a file
        except (OSError, subprocess.SubprocessError):
            return function
    return ca.external(name, so)
