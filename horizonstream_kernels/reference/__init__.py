"""Plain-PyTorch references of every op: obviously correct, differentiable, slow."""
from .gla import chunk_gla_reference, naive_recurrent_gla
from .local_attention import local_attention_mask, reference_local_attention, rope3d_reference

__all__ = [
    "naive_recurrent_gla",
    "chunk_gla_reference",
    "reference_local_attention",
    "rope3d_reference",
    "local_attention_mask",
]
