"""Operand roundings shared by the emulation scripts (emulate_gla_bwd_rounding.py,
emulate_gd_state_rounding.py): each takes an fp64 tensor and returns, in fp64, what a
tensor-core product would see of it."""
import torch


def tf32(x):
    """Round to TF32 (10-bit mantissa, nearest; what cvt.rna.tf32 gives)."""
    i = x.float().contiguous().view(torch.int32)
    return ((i + 0x1000) & ~0x1FFF).view(torch.float32).double()


def bf16(x):
    return x.to(torch.bfloat16).double()


def bf16_hi_lo(x):
    """x as the sum of two bf16 values (the split operands of chunk_grad16_kernel)."""
    hi = x.to(torch.bfloat16).double()
    return hi + (x - hi).to(torch.bfloat16).double()


def exact(x):
    return x
