"""Small C loops of the `cpu` fast path, compiled once per machine and loaded with ctypes.

``build(name, source, functions)`` compiles `source` with the system C compiler (``$CC``, else
``cc`` or ``gcc``) and caches the library under ``$RTN_EXPLORER_CACHE`` (default
``~/.cache/rtn-explorer``), keyed by the source, the flags, the compiler's version and the CPU's
feature flags; it returns the loaded library, or raises `NativeUnavailable` with the reason (no
compiler, a read-only cache, a failed build). `Loop` builds one on first use and checks it against
torch; callers keep a torch path for when it is unavailable (and when ``$RTN_EXPLORER_PORTABLE``
forces the portable path).
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Callable

from agents.fast.kernels import PORTABLE_ENV, portable_forced

__all__ = ["FLAGS", "NativeUnavailable", "build", "Loop"]

#: ``-ffp-contract=off``: a loop's multiply-adds are fused only where its source calls ``fmaf``
#: (the fused update repeats torch's float32 operations exactly).
FLAGS = ["-O3", "-march=native", "-mprefer-vector-width=512", "-fno-math-errno", "-ffp-contract=off",
         "-shared", "-fPIC"]


class NativeUnavailable(RuntimeError):
    """The C loop could not be built or loaded here (the message says why)."""


def _cpu_id() -> str:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return os.uname().machine
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            return line
    return os.uname().machine


def build(name: str, source: str, functions: dict[str, tuple[object, list]]) -> ctypes.CDLL:
    """Compile (once per source, flags, compiler and CPU) and load `source` as ``<name>_<key>.so``.

    functions: ``{symbol: (restype, argtypes)}``, set on the loaded library."""
    try:
        cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
        if not cc:
            raise NativeUnavailable("no C compiler found ($CC, cc, gcc)")
        version = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30).stdout
        key = hashlib.sha256("\n".join([source, " ".join(FLAGS), version, _cpu_id()]).encode()).hexdigest()[:16]
        cache = Path(os.environ.get("RTN_EXPLORER_CACHE") or Path.home() / ".cache" / "rtn-explorer")
        so = cache / f"{name}_{key}.so"
        if not so.exists():
            cache.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=cache) as tmp:
                src = Path(tmp) / f"{name}.c"
                src.write_text(source)
                out = Path(tmp) / so.name
                r = subprocess.run([cc, *FLAGS, "-o", str(out), str(src), "-lm"], capture_output=True, text=True,
                                   timeout=120)
                if r.returncode != 0:
                    raise NativeUnavailable(f"{cc} failed: {r.stderr.strip()[:500]}")
                os.replace(out, so)  # atomic: concurrent builders never load a half-written file
        lib = ctypes.CDLL(str(so))
        for symbol, (restype, argtypes) in functions.items():
            f = getattr(lib, symbol)
            f.restype = restype
            f.argtypes = argtypes
        return lib
    except NativeUnavailable:
        raise
    except Exception as e:  # read-only home, a timeout, a missing symbol, ...
        raise NativeUnavailable(f"{type(e).__name__}: {e}") from e


class Loop:
    """A C library built on first use (`build`) and used only if ``check(lib)`` (its self-check
    against torch) is True; else `error` says why and callers take their torch path.

    ``lib()``: the library or None. ``available()``, ``unavailable_reason()``. ``disable(reason)``
    turns it off (a later, stricter check failed; tests)."""

    def __init__(self, name: str, source: str, functions: dict[str, tuple[object, list]],
                 check: Callable[[ctypes.CDLL], bool] | None = None, mismatch: str = "its self-check failed"):
        self.name, self.source, self.functions = name, source, functions
        self.check, self.mismatch = check, mismatch
        self._lib: ctypes.CDLL | None = None
        self.error: str | None = None

    def lib(self) -> ctypes.CDLL | None:
        if portable_forced():
            return None
        if self._lib is None and self.error is None:
            try:
                lib = build(self.name, self.source, self.functions)
                if self.check is None or self.check(lib):
                    self._lib = lib
                else:
                    self.error = self.mismatch
            except NativeUnavailable as e:  # no compiler, read-only home, ...: the caller falls back
                self.error = str(e)
        return self._lib

    def available(self) -> bool:
        """Whether the loop was built here (and passed its check)."""
        return self.lib() is not None

    def unavailable_reason(self) -> str | None:
        """Why `available()` is False (None when it is True)."""
        if portable_forced():
            return f"portable path forced ({PORTABLE_ENV}=1)"
        self.lib()
        return self.error

    def disable(self, reason: str) -> None:
        self._lib, self.error = None, reason

    def enable(self) -> None:
        """Undo `disable`: build and check again on the next use."""
        self._lib, self.error = None, None
