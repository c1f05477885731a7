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
