"""horizonstream_kernels: fused CPU/CUDA kernels for gated linear attention.

Public ops (see README and docs): `chunk_gla`, `fused_recurrent_gla`, `gla_step`,
`chunk_gated_delta`, `fused_recurrent_gated_delta`, `gated_delta_step`, `local_attention`,
`rope3d`.
References (plain PyTorch): `horizonstream_kernels.reference`.
"""
from ._extension import extension_loaded, has_cuda_kernels
from .gated_delta import chunk_gated_delta, fused_recurrent_gated_delta, gated_delta_step
from .gla import chunk_gla, fused_recurrent_gla, gla_step
from .local_attention import local_attention, rope3d
from . import reference

__version__ = "0.1.0"

__all__ = [
    "chunk_gla",
    "fused_recurrent_gla",
    "gla_step",
    "chunk_gated_delta",
    "fused_recurrent_gated_delta",
    "gated_delta_step",
    "local_attention",
    "rope3d",
    "reference",
    "extension_loaded",
    "has_cuda_kernels",
]
