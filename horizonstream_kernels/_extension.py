"""Loading of the compiled extension (horizonstream_kernels._C) and backend selection.

Importing the package never requires the extension: the reference path is plain PyTorch.
The compiled ops raise a clear error when the extension (or its CUDA part) is missing.
"""
from __future__ import annotations

import torch

try:
    from . import _C  # noqa: F401  (loading it runs the TORCH_LIBRARY registrations)

    _IMPORT_ERROR: Exception | None = None
except ImportError as exc:  # not built: only backend="reference" works
    _C = None
    _IMPORT_ERROR = exc

BACKENDS = ("auto", "reference")


def extension_loaded() -> bool:
    """True when the compiled C++ extension could be imported."""
    return _C is not None


def has_cuda_kernels() -> bool:
    """True when the extension was compiled with its CUDA kernels."""
    return _C is not None and bool(getattr(_C, "built_with_cuda", 0))


# Registrations are fixed once _C is imported, so torch.compile may evaluate this once while
# tracing and keep the answer (dynamo cannot put the dispatcher query itself in a graph).
@torch.compiler.assume_constant_result
def has_kernel(qualname: str, dispatch_key: str) -> bool:
    """True when the custom op `qualname` has an implementation for `dispatch_key`."""
    return _C is not None and torch._C._dispatch_has_kernel_for_dispatch_key(qualname, dispatch_key)


def kernel_for(qualname: str, device: torch.device) -> bool:
    """True when this build has a compiled kernel of `qualname` for `device`."""
    key = {"cpu": "CPU", "cuda": "CUDA"}.get(device.type)
    return key is not None and has_kernel(qualname, key)


def use_reference(op: str, backend: str, device: torch.device,
                  kernel: str = "horizonstream::chunk_gla_fwd") -> bool:
    """Decides between the compiled kernel and the reference path for one call.

    backend="reference" forces the plain-PyTorch path. backend="auto" runs the compiled
    kernel of the tensors' device and raises (never silently falls back) when this build
    has none for that device.
    """
    if backend not in BACKENDS:
        raise ValueError(f"{op}: backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "reference":
        return True
    if _C is None:
        raise RuntimeError(
            f"{op}: the compiled extension horizonstream_kernels._C is not available "
            f"({_IMPORT_ERROR}); build it with `pip install --no-build-isolation -e .` "
            "or pass backend='reference'"
        )
    if device.type == "cuda" and not has_kernel(kernel, "CUDA"):
        why = ("it was built without CUDA/nvcc, or with HORIZONSTREAM_FORCE_CPU=1"
               if not has_cuda_kernels() else "this op has no CUDA kernel yet")
        raise RuntimeError(
            f"{op}: this build of horizonstream_kernels has no CUDA kernels for it ({why}); "
            "move the tensors to the CPU or pass backend='reference'"
        )
    if device.type not in ("cpu", "cuda"):
        raise RuntimeError(
            f"{op}: no kernel for device type {device.type!r}; pass backend='reference'"
        )
    return False
