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
