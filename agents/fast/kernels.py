"""Which fast kernels run on this machine: decided by running each once on small inputs (the probe).

A fast kernel is used only where the probe ran it here and its values matched the reference path
(plain torch ops in float32). Whether an op merely exists decides nothing: on an AVX2-only CPU
oneDNN's bf16 convolution exists and raises when called, and bf16 arithmetic is emulated.

* ``fused_fp32`` / ``fused_bf16``: oneDNN's fused convolution + ReLU and linear + ReLU in that dtype
  (`agents.fast.fused_q`). ``fused_bf16`` is also this suite's test of native bf16 on the CPU: where
  it fails, precision "auto" runs float32 (`resolve_precision`).
* The C loops (`agents.fast.native.Loop`) check themselves against torch on first use.

``RTN_EXPLORER_PORTABLE=1`` forces the portable path on any machine: no fused oneDNN kernel, no C
loop, precision "auto" is float32. CI runs the tests of both paths under it as well.
"""
from __future__ import annotations

import functools
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import torch
import torch.nn.functional as F

__all__ = ["PORTABLE_ENV", "Kernels", "kernels", "probe", "portable_forced", "cpu_flags", "cpu_model", "bf16_native",
           "resolve_precision", "PRECISION_CHOICES"]

#: Environment variable that forces the portable path (any value but "" and "0").
PORTABLE_ENV = "RTN_EXPLORER_PORTABLE"
#: Precision requests: "auto" resolves per machine to bf16 where it is native, else fp32.
PRECISION_CHOICES = ("auto", "fp32", "bf16")
#: The CPU feature flags that decide which kernels can be native (recorded, not used to decide).
RELEVANT_FLAGS = ("avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512dq", "avx512_bf16", "avx_ne_convert",
                  "amx_tile", "amx_bf16")


def portable_forced() -> bool:
    """Whether ``$RTN_EXPLORER_PORTABLE`` forces the portable path."""
    return os.environ.get(PORTABLE_ENV, "") not in ("", "0")


def cpu_flags() -> list[str]:
    """The `RELEVANT_FLAGS` this CPU has (from /proc/cpuinfo; [] where it cannot be read)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    for line in text.splitlines():
        if line.startswith(("flags", "Features")):
            have = set(line.split(":", 1)[1].split())
            return [f for f in RELEVANT_FLAGS if f in have]
    return []


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo's "model name"; else platform.processor() or the machine type)."""
    import platform

    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@dataclass(frozen=True)
class Kernels:
    """The probe's verdict. ``reasons[kernel]``: why a kernel is off (absent when it is on)."""

    portable: bool          # forced by $RTN_EXPLORER_PORTABLE
    fused_fp32: bool        # oneDNN fused conv/linear + ReLU, float32
    fused_bf16: bool        # the same in bfloat16 (native bf16 on this CPU)
    cpu_flags: tuple[str, ...] = ()
    reasons: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cpu_flags"] = list(self.cpu_flags)
        d["bf16_native"] = self.fused_bf16
        return d


def _ops():
    mk = getattr(torch.ops, "mkldnn", None)
    return getattr(mk, "_convolution_pointwise", None), getattr(mk, "_linear_pointwise", None)


def _check_fused(dtype: torch.dtype, conv: Callable | None, linear: Callable | None) -> str | None:
    """None if fused conv+ReLU and linear+ReLU run in `dtype` and match float32 torch, else why not."""
    if conv is None or linear is None or not torch.backends.mkldnn.is_available():
        return "oneDNN's fused pointwise ops are not in this torch build"
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 6, 9, 9, generator=g).to(dtype)
    w = (torch.randn(16, 6, 5, 5, generator=g) * 0.2).to(dtype)
    b = (torch.randn(16, generator=g) * 0.1).to(dtype)
    h = torch.rand(3, 40, generator=g).to(dtype)
    lw = (torch.randn(8, 40, generator=g) * 0.2).to(dtype)
    lb = (torch.randn(8, generator=g) * 0.1).to(dtype)
    tol = 1e-5 if dtype == torch.float32 else 3e-2  # bf16: the output's own rounding
    try:
        with torch.inference_mode():
            for layout in (torch.contiguous_format, torch.channels_last):
                xl, wl = x.contiguous(memory_format=layout), w.contiguous(memory_format=layout)
                got = conv(xl, wl, b, [0, 0], [1, 1], [1, 1], 1, "relu", [], "").float()
                ref = torch.relu(F.conv2d(x.float(), w.float(), b.float()))
                if got.shape != ref.shape or not torch.allclose(got, ref, rtol=tol, atol=tol):
                    return f"fused convolution in {dtype} differs from the reference"
            got = linear(h, lw, lb, "relu", [], "").float()
            ref = torch.relu(F.linear(h.float(), lw.float(), lb.float()))
            if got.shape != ref.shape or not torch.allclose(got, ref, rtol=tol, atol=tol):
                return f"fused linear in {dtype} differs from the reference"
    except Exception as e:  # e.g. "bf16 path needs the cpu support avx_ne_convert or avx512bw, ..."
        return f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"
    return None


def probe(conv: Callable | None = None, linear: Callable | None = None, portable: bool | None = None) -> Kernels:
    """Run every fast kernel once here (uncached; `kernels()` caches it). conv, linear: the fused ops
    to test (default: oneDNN's; tests pass broken ones); portable: default `portable_forced()`."""
    portable = portable_forced() if portable is None else portable
    flags = tuple(cpu_flags())
    if portable:
        why = f"portable path forced ({PORTABLE_ENV}=1)"
        return Kernels(True, False, False, flags, {"fused_fp32": why, "fused_bf16": why})
    dconv, dlin = _ops()
    conv, linear = conv or dconv, linear or dlin
    reasons = {}
    for name, dtype in (("fused_fp32", torch.float32), ("fused_bf16", torch.bfloat16)):
        why = _check_fused(dtype, conv, linear)
        if why:
            reasons[name] = why
    return Kernels(False, "fused_fp32" not in reasons, "fused_bf16" not in reasons, flags, reasons)


@functools.lru_cache(maxsize=2)
def _cached(portable: bool) -> Kernels:
    return probe(portable=portable)


def kernels() -> Kernels:
    """This machine's verdict, probed once per process (and per value of the portable switch)."""
    return _cached(portable_forced())


def bf16_native(device: torch.device | str = "cpu") -> bool:
    """Whether bf16 arithmetic is native on `device`: CUDA's own report; on the CPU the probe's."""
    device = torch.device(device)
    if device.type == "cuda":
        return not portable_forced() and torch.cuda.is_bf16_supported()
    return kernels().fused_bf16


def resolve_precision(requested: str, device: torch.device | str = "cpu") -> str:
    """"auto" -> "bf16" where bf16 is native on `device`, else "fp32"; "fp32" and "bf16" as given
    (bf16 where it is not native runs, emulated and slowly, through torch's reference kernels)."""
    if requested not in PRECISION_CHOICES:
        raise ValueError(f"precision={requested!r}; allowed values: {', '.join(map(repr, PRECISION_CHOICES))}")
    if requested == "auto":
        return "bf16" if bf16_native(device) else "fp32"
    return requested
