"""Plain-PyTorch references of every op: obviously correct, differentiable, slow."""
from .gla import chunk_gla_reference, naive_recurrent_gla

__all__ = ["naive_recurrent_gla", "chunk_gla_reference"]
