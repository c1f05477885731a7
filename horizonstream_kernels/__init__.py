"""horizonstream_kernels: fused CPU/CUDA kernels for gated linear attention.

Public ops (see README and docs): `chunk_gla`, `fused_recurrent_gla`, `gla_step`.
References (plain PyTorch): `horizonstream_kernels.reference`.
"""
from ._extension import extension_loaded, has_cuda_kernels
from .gla import chunk_gla, fused_recurrent_gla, gla_step
from . import reference

__version__ = "0.1.0"

__all__ = [
    "chunk_gla",
    "fused_recurrent_gla",
    "gla_step",
    "reference",
    "extension_loaded",
    "has_cuda_kernels",
]
