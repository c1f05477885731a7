"""Build of horizonstream_kernels._C.

Always a C++ extension from csrc/*.cpp and csrc/cpu/*.cpp. When the installed torch has
CUDA (torch.version.cuda) and nvcc is found, csrc/cuda/*.cu are compiled into the same
module as a CUDAExtension (no GPU is needed to build). HORIZONSTREAM_FORCE_CPU=1 forces
the CPU-only build. HORIZONSTREAM_CUDA_SOURCES=gla,gated_delta (stems of csrc/cuda/*.cu) is
for kernel development on a GPU machine: only those files are compiled, which cuts the
build to the slowest of them, and the other ops then have no CUDA kernels in that build.
"""
import glob
import os
import shutil
import sys

from setuptools import setup

import torch
from torch.utils import cpp_extension

ROOT = os.path.dirname(os.path.abspath(__file__))


def _nvcc_available() -> bool:
    home = cpp_extension.CUDA_HOME
    if home and os.path.exists(os.path.join(home, "bin", "nvcc")):
        return True
    return shutil.which("nvcc") is not None


def _sources(pattern: str) -> list[str]:
    # Relative paths: setuptools rejects absolute source paths in editable builds.
    return sorted(os.path.relpath(p, ROOT) for p in glob.glob(os.path.join(ROOT, pattern)))


def build_extension():
    cpp_sources = _sources("csrc/*.cpp") + _sources("csrc/cpu/*.cpp")
    cuda_sources = _sources("csrc/cuda/*.cu")
    only = [x.strip() for x in os.environ.get("HORIZONSTREAM_CUDA_SOURCES", "").split(",") if x.strip()]
    if only:
        stems = {os.path.splitext(os.path.basename(p))[0]: p for p in cuda_sources}
        unknown = sorted(set(only) - set(stems))
        if unknown:
            raise SystemExit(f"HORIZONSTREAM_CUDA_SOURCES: no csrc/cuda/{unknown[0]}.cu (have {sorted(stems)})")
        # a stem brings the files named after it: local_attention.cu declares the per-dtype
        # kernels that local_attention_{bf16,fp16,fp32}.cu instantiate (the module would not load
        # without them), and gated_delta's ops need gated_delta_prepare.cu's fused prologue (run
        # 6 built gated_delta alone: its prepare tests failed, its timings paid the unfused one)
        wanted = {s for s in stems if any(s == x or s.startswith(x + "_") for x in only)}
        cuda_sources = [p for s, p in stems.items() if s in wanted]
    force_cpu = os.environ.get("HORIZONSTREAM_FORCE_CPU", "0") not in ("", "0")
    with_cuda = (
        not force_cpu
        and torch.version.cuda is not None
        and _nvcc_available()
        and len(cuda_sources) > 0
    )
    cxx_flags = ["-O3", "-fno-math-errno", "-fno-trapping-math", "-Wall", "-Wno-unknown-pragmas"]
    link_flags = []
    if sys.platform.startswith("linux"):
        # at::parallel_for is header code built on `#pragma omp parallel`: without -fopenmp
        # in *our* compile it silently runs on one thread. torch's own libgomp is reused.
        cxx_flags.append("-fopenmp")
        link_flags.append("-fopenmp")
    define_macros = [("HS_WITH_CUDA", "1" if with_cuda else "0")]
    include_dirs = [os.path.join(ROOT, "csrc")]
    if with_cuda:
        return cpp_extension.CUDAExtension(
            "horizonstream_kernels._C",
            cpp_sources + cuda_sources,
            include_dirs=include_dirs,
            define_macros=define_macros,
            extra_link_args=link_flags,
            extra_compile_args={
                "cxx": cxx_flags,
                "nvcc": ["-O3", "--use_fast_math", "-lineinfo", "--expt-relaxed-constexpr"],
            },
        )
    return cpp_extension.CppExtension(
        "horizonstream_kernels._C",
        cpp_sources,
        include_dirs=include_dirs,
        define_macros=define_macros,
        extra_compile_args={"cxx": cxx_flags},
        extra_link_args=link_flags,
    )


setup(
    ext_modules=[build_extension()],
    cmdclass={"build_ext": cpp_extension.BuildExtension},
)
