"""The machine's C compiler, for the code CasADi generates and our few GIL-free helpers.

Shared objects are built once per machine and kept under ``cache_dir()``, named by a hash of
what went into them, so concurrent processes and later runs reuse them. Without a working
compiler every caller gets None and falls back to code that needs none (slower, same results).
This module never imports rclpy.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from typing import Any, Callable, Optional

CC_FLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")
"""Flags of the C compiler. -ffp-contract=off: no fused multiply-add, so the compiled code
rounds like the CasADi virtual machine and does not depend on the CPU's FMA support."""


def cache_dir() -> str:
    """Where compiled functions are kept: $BCMHE_CACHE_DIR, else ~/.cache/bcmhe_ros."""
    return os.environ.get("BCMHE_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "bcmhe_ros")


def c_compiler() -> Optional[str]:
    """$CC, else ``cc`` or ``gcc`` on the PATH, else None."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


def cached_build(name: str, key: str, write_source: Callable[[str], str],
                 cc: str) -> Optional[str]:
    """The shared object ``<cache_dir>/<name>_<key>.so``, built from the C file that
    ``write_source(directory)`` writes (it returns its path) unless it is there already; None
    when the compiler fails."""
    directory = cache_dir()
    so = os.path.join(directory, f"{name}_{key}.so")
    if os.path.exists(so):
        return so
    try:
        os.makedirs(directory, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=directory) as tmp:
            out = os.path.join(tmp, f"{name}.so")
            subprocess.run([cc, *CC_FLAGS, write_source(tmp), "-o", out, "-lm"],
                           check=True, capture_output=True, timeout=300)
            os.replace(out, so)      # atomic: concurrent processes never see half a file
    except (OSError, subprocess.SubprocessError):
        return None
    return so


def compile_c_source(name: str, source: str) -> Optional[str]:
    """Path of a shared object built from the C ``source`` (cached by a hash of the source, the
    compiler and the flags), or None when no C compiler works."""
    cc = c_compiler()
    if not cc:
        return None
    key = hashlib.sha256((source + " ".join(CC_FLAGS) + cc).encode()).hexdigest()[:20]

    def write(tmp):
        path = os.path.join(tmp, f"{name}.c")
        with open(path, "w") as f:
            f.write(source)
        return path

    return cached_build(name, key, write, cc)


_lock = threading.RLock()         # re-entrant: a binding may load another library
_loaded: dict = {}


def load_once(name: str, source: str, bind: Callable[[ctypes.CDLL], Any]) -> Any:
    """``bind(the loaded shared object)`` of the C ``source``, built, loaded and bound once
    per process and ``name``; None (also on later calls) when no C compiler works."""
    with _lock:
        if name not in _loaded:
            so = compile_c_source(name, source)
            _loaded[name] = bind(ctypes.CDLL(so)) if so is not None else None
        return _loaded[name]
