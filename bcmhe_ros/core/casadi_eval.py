"""Calling CasADi Functions from numpy without per-call conversion cost.

Passing numpy arrays to ``Function.__call__`` converts every input to a DM element by element,
which costs more than evaluating our small functions (measured: 0.47 ms of a 0.82 ms call with
4.6k input doubles). ``Function.buffer()`` evaluates on caller-owned contiguous buffers
instead. ``BufferedFunction`` keeps one set of bound buffers per thread, so worker threads
can evaluate the same function concurrently (CasADi releases the GIL while it evaluates).
"""
from __future__ import annotations

import functools
import threading

import casadi as ca
import numpy as np

from . import gil_free
from .c_compiler import CC_FLAGS, c_compiler, cache_dir, cached_build  # noqa: F401 (re-exported)

SYMBOLIC_LOCK = threading.RLock()
"""Held while CasADi symbolic expressions are built (and their C code generated). CasADi
can release the GIL inside its calls, and its symbolic graphs share nodes (cached constants)
whose reference counts are not atomic: two estimators built at once in two threads crashed
the process once (a segfault in ``ca.jacobian`` while the other thread was in
``ca.Function``). Evaluating built Functions needs no lock."""


def built_under_lock(build):
    """Decorator: ``build`` (a function that makes CasADi expressions) runs under
    ``SYMBOLIC_LOCK``."""
    @functools.wraps(build)
    def locked(*args, **kwargs):
        with SYMBOLIC_LOCK:
            return build(*args, **kwargs)
    return locked


def _require_dense(function: ca.Function) -> None:
    """Our fast paths move plain column-major arrays: every input and output must be dense."""
    for kind, n, sparsity in (("input", function.n_in(), function.sparsity_in),
                              ("output", function.n_out(), function.sparsity_out)):
        for i in range(n):
            if not sparsity(i).is_dense():
                raise ValueError(f"{function.name()}: {kind} {i} must be dense")


def _load_inputs(name: str, buffers, args) -> None:
    """Copy each argument's column-major values into its input buffer, checking sizes."""
    if len(args) != len(buffers):
        raise TypeError(f"{name} takes {len(buffers)} inputs, got {len(args)}")
    for dst, a in zip(buffers, args):
        a = np.asarray(a, dtype=float)
        if a.size != dst.size:
            raise ValueError(f"{name}: input of {a.size} values, expected {dst.size}")
        dst[:] = a.ravel(order="F")


def _shaped_copies(buffers, shapes):
    """The output buffers as arrays of the outputs' shapes (copies: buffers are reused)."""
    return [o.reshape(shape, order="F").copy() for o, shape in zip(buffers, shapes)]


class BufferedFunction:
    """A CasADi Function evaluated on numpy arrays through per-thread FunctionBuffers."""

    def __init__(self, function: ca.Function):
        _require_dense(function)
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
        _load_inputs(self.function.name(), ins, args)
        evaluate()
        if buf.ret() != 0:
            raise RuntimeError(f"{self.function.name()}: evaluation failed (code {buf.ret()})")
        return _shaped_copies(outs, self._shapes_out)

    def call_into(self, inputs, outputs):
        """Evaluate on arrays whose memory already holds the column-major nonzeros."""
        res = self(*[np.ravel(a, order="K") for a in inputs])
        for dst, r in zip(outputs, res):
            dst.reshape(-1)[:] = r.ravel(order="F")


# --- compiled functions -----------------------------------------------------------------------
def compile_shared_object(function):
    """Path of a shared object holding `function` (or a list of functions, compiled together:
    code they share, such as the solver inside maps of several sizes, is generated once), or
    None when no C compiler works.

    Cached under ``cache_dir()`` by a hash of the functions, the CasADi version, the compiler
    and the flags, so each is compiled once per machine.
    """
    import hashlib
    import os

    cc = c_compiler()
    if not cc:
        return None
    functions = list(function) if isinstance(function, (list, tuple)) else [function]
    key = hashlib.sha256(("".join(f.serialize() for f in functions) + ca.__version__
                          + " ".join(CC_FLAGS) + cc).encode()).hexdigest()[:20]
    name = functions[0].name()

    def write(tmp):
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for f in functions:
            cg.add(f)
        cg.generate(tmp + os.sep)
        return os.path.join(tmp, f"{name}.c")

    return cached_build(name, key, write, cc)


def compiled(function: ca.Function, enabled: bool = True) -> ca.Function:
    """`function` compiled to C and loaded back as a CasADi ``external`` (same signature).

    Returns `function` itself when disabled or when no C compiler works (CasADi's virtual
    machine then evaluates it, ~5x slower).
    """
    so = compile_shared_object(function) if enabled else None
    return function if so is None else ca.external(function.name(), so)


class NativeFunction:
    """A compiled CasADi function called through ctypes, which releases the GIL.

    CasADi's own Python call holds the GIL while a compiled (external) function runs, and its
    ``map(..., 'thread')`` was slower than serial here; a ctypes call into the generated C lets
    worker threads really run in parallel. Each thread has its own work vectors. Same inputs
    and outputs as ``BufferedFunction``; falls back to it when nothing can be compiled.
    """

    def __new__(cls, function: ca.Function, enabled: bool = True, shared_object=None):
        so = shared_object or (compile_shared_object(function) if enabled else None)
        if so is None:
            return BufferedFunction(function)
        self = super().__new__(cls)
        self._init(function, so)
        return self

    @classmethod
    def many(cls, functions, enabled: bool = True):
        """One callable per function, all compiled into one shared object."""
        so = compile_shared_object(functions) if enabled else None
        return [cls(f, enabled, so) for f in functions]

    def _init(self, function, so):
        import ctypes

        _require_dense(function)
        self.function = function
        lib = ctypes.CDLL(so)
        name = function.name()
        if getattr(lib, f"{name}_casadi_int_size", None) is not None:
            int_size = lib[f"{name}_casadi_int_size"]()
        else:
            int_size = ctypes.sizeof(ctypes.c_longlong)
        cint = {4: ctypes.c_int32, 8: ctypes.c_int64}[int_size]
        sizes = [cint() for _ in range(4)]
        lib[f"{name}_work"](*[ctypes.byref(v) for v in sizes])
        self._sz_arg, self._sz_res, self._sz_iw, self._sz_w = (int(v.value) for v in sizes)
        self._eval = lib[name]
        self._eval.restype = ctypes.c_int
        self._address = ctypes.cast(self._eval, ctypes.c_void_p).value
        self._ctypes, self._cint = ctypes, cint
        self._lib = lib
        self._n_in = [function.nnz_in(i) for i in range(function.n_in())]
        self._shapes_out = [function.size_out(i) for i in range(function.n_out())]
        self._local = threading.local()
        self._slots: dict = {}                # pool thread -> its work arrays (``job``)

    def _slot(self):
        slot = getattr(self._local, "slot", None)
        if slot is None:
            ct = self._ctypes
            dbl_p = ct.POINTER(ct.c_double)
            ins = [np.zeros(n) for n in self._n_in]
            outs = [np.zeros(int(np.prod(s))) for s in self._shapes_out]
            arg = (dbl_p * max(self._sz_arg, 1))()
            res = (dbl_p * max(self._sz_res, 1))()
            for i, a in enumerate(ins):
                arg[i] = a.ctypes.data_as(dbl_p)
            for i, a in enumerate(outs):
                res[i] = a.ctypes.data_as(dbl_p)
            iw = (self._cint * max(self._sz_iw, 1))()
            w = (ct.c_double * max(self._sz_w, 1))()
            slot = self._local.slot = (ins, outs, arg, res, iw, w)
        return slot

    def call_into(self, inputs, outputs):
        """Evaluate in place, without copies: each array is C-contiguous and its memory is
        the column-major nonzeros of that input/output (e.g. a row slice of a bigger array)."""
        ins, outs, arg, res, iw, w = self._slot()
        dbl_p = self._ctypes.POINTER(self._ctypes.c_double)
        for i, a in enumerate(inputs):
            if a.dtype != np.float64 or not a.flags.c_contiguous or a.size != self._n_in[i]:
                raise ValueError(f"{self.function.name()}: input {i} must be {self._n_in[i]} contiguous doubles")
            arg[i] = a.ctypes.data_as(dbl_p)
        for i, a in enumerate(outputs):
            if a.dtype != np.float64 or not a.flags.c_contiguous or a.size != outs[i].size:
                raise ValueError(f"{self.function.name()}: output {i} must be {outs[i].size} contiguous doubles")
            res[i] = a.ctypes.data_as(dbl_p)
        try:
            code = self._eval(arg, res, iw, w, 0)
        finally:                           # back to the slot's own buffers for __call__
            for i, a in enumerate(ins):
                arg[i] = a.ctypes.data_as(dbl_p)
            for i, a in enumerate(outs):
                res[i] = a.ctypes.data_as(dbl_p)
        if code != 0:
            raise RuntimeError(f"{self.function.name()}: evaluation failed (code {code})")

    def _raw(self):
        raw = getattr(self._local, "raw", None)
        if raw is None:
            ct = self._ctypes
            raw = self._local.raw = ((ct.c_void_p * max(self._sz_arg, 1))(),
                                     (ct.c_void_p * max(self._sz_res, 1))(),
                                     (self._cint * max(self._sz_iw, 1))(),
                                     (ct.c_double * max(self._sz_w, 1))())
        return raw

    def call_addresses(self, in_addresses, out_addresses):
        """Evaluate on raw addresses (ints) of buffers laid out as ``call_into`` requires.

        No checks: for loops over row slices of arrays the caller allocated and checked once
        (``core.window_landmarks``), where ``call_into``'s checks and ctypes casts cost more
        than the evaluation itself."""
        arg, res, iw, w = self._raw()
        arg[:len(in_addresses)] = in_addresses
        res[:len(out_addresses)] = out_addresses
        code = self._eval(arg, res, iw, w, 0)
        if code != 0:
            raise RuntimeError(f"{self.function.name()}: evaluation failed (code {code})")

    def call_many(self, in_table: np.ndarray, out_table: np.ndarray):
        """Evaluate once per row of ``in_table`` (n, n_in) and ``out_table`` (n, n_out): int64
        addresses of buffers laid out as ``call_into`` requires, unchecked like
        ``call_addresses``; the rows in order, in one ctypes call (``bcmhe_call_many``), so the
        GIL is released for all of them, not taken back between calls (``core.gil_free``).
        Without the helper compiled, a loop of ``call_addresses``."""
        many = gil_free.library()
        n = in_table.shape[0]
        if n == 0:
            return
        if many is None:
            for ins, outs in zip(in_table.tolist(), out_table.tolist()):
                self.call_addresses(ins, outs)
            return
        if (in_table.dtype != np.int64 or out_table.dtype != np.int64
                or not (in_table.flags.c_contiguous and out_table.flags.c_contiguous)
                or out_table.shape[0] != n):
            raise ValueError(f"{self.function.name()}: call_many needs C-contiguous int64 "
                             "address tables with one row per call")
        arg, res, iw, w = self._raw()
        code = many.call_many(self._address, n, in_table.shape[1], out_table.shape[1],
                              in_table.ctypes.data, out_table.ctypes.data, arg, res, iw, w)
        if code != 0:
            raise RuntimeError(f"{self.function.name()}: evaluation failed (code {code})")

    def job(self, in_table: np.ndarray, out_table: np.ndarray, slot: int) -> tuple:
        """The words of a ``gil_free`` job that evaluates like ``call_many``, on work arrays
        of its own for the pool thread ``slot`` (made on first use, by the caller)."""
        arrays = self._slots.get(slot)
        if arrays is None:
            ct = self._ctypes
            arrays = self._slots[slot] = ((ct.c_void_p * max(self._sz_arg, 1))(),
                                          (ct.c_void_p * max(self._sz_res, 1))(),
                                          (self._cint * max(self._sz_iw, 1))(),
                                          (ct.c_double * max(self._sz_w, 1))())
        return (self._address, in_table.shape[0], in_table.shape[1], out_table.shape[1],
                in_table.ctypes.data, out_table.ctypes.data,
                *(self._ctypes.addressof(a) for a in arrays))

    def __call__(self, *args):
        ins, outs, arg, res, iw, w = self._slot()
        _load_inputs(self.function.name(), ins, args)
        code = self._eval(arg, res, iw, w, 0)
        if code != 0:
            raise RuntimeError(f"{self.function.name()}: evaluation failed (code {code})")
        return _shaped_copies(outs, self._shapes_out)
