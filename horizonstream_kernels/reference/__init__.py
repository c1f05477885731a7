"""Plain-PyTorch references of every op: obviously correct, differentiable, slow."""
from .gated_delta import chunk_gated_delta_reference, naive_recurrent_gated_delta
from .gla import chunk_gla_reference, naive_recurrent_gla
from .local_attention import local_attention_mask, reference_local_attention, rope3d_reference

__all__ = [
    "naive_recurrent_gla",
    "chunk_gla_reference",
    "naive_recurrent_gated_delta",
    "chunk_gated_delta_reference",
    "reference_local_attention",
    "rope3d_reference",
    "local_attention_mask",
]
