import os

import pytest
import torch
from hypothesis import HealthCheck, settings

import horizonstream_kernels as hk

torch.set_num_threads(2)

settings.register_profile(
    "default",
    max_examples=int(os.environ.get("HS_HYPOTHESIS_EXAMPLES", "40")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    derandomize=os.environ.get("CI", "") != "",
)
settings.load_profile("default")


def _device_params():
    params = [pytest.param("cpu", id="cpu")]
    params.append(
        pytest.param(
            "cuda",
            id="cuda",
            marks=[
                pytest.mark.cuda,
                pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device"),
            ],
        )
    )
    return params


DEVICES = _device_params()


def require_kernel(device: str) -> None:
    """Skips a compiled-kernel test on a device this build has no kernel for."""
    if not hk.extension_loaded():
        pytest.fail("the compiled extension is not built; run `pip install --no-build-isolation -e .`")
    if device == "cuda" and not hk.has_cuda_kernels():
        pytest.skip("this build has no CUDA kernels")


@pytest.fixture(params=DEVICES)
def device(request):
    return request.param


def exact_dtype_and_tol(device: str):
    """Input dtype and relative tolerance for "exact" comparisons with the fp64 recurrence:
    fp64 on the CPU (rounding only); fp32 on CUDA, whose kernels take fp32/bf16/fp16."""
    if device == "cuda":
        return torch.float32, 1e-4
    return torch.float64, 1e-10


def poison_cuda_cache(device: str) -> None:
    """Fills the CUDA caching allocator's free blocks with NaN so that an output element a
    kernel forgets to write shows up as NaN instead of a stale correct value."""
    if device != "cuda":
        return
    free, _ = torch.cuda.mem_get_info()
    n = min(free // 4, 2**28) // 2  # a generous slab, well within the card
    junk = torch.full((n,), float("nan"), device=device)
    del junk
