# Builds the operator library (csrc/ops.cpp + csrc/cpu/*.cpp) against libtorch, for IDEs
# (compile_commands.json) and the C++ smoke test. The Python package is built by setup.py.
#
#   cmake -S . -B build-cmake -DCMAKE_PREFIX_PATH="$(python3 -c 'import torch; print(torch.utils.cmake_prefix_path)')"
#   cmake --build build-cmake -j && ./build-cmake/hs_smoke_test
cmake_minimum_required(VERSION 3.18)
project(horizonstream_kernels LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Torch REQUIRED)
find_package(OpenMP)

file(GLOB HS_CPU_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/csrc/cpu/*.cpp)
add_library(horizonstream_ops SHARED ${CMAKE_CURRENT_SOURCE_DIR}/csrc/ops.cpp ${HS_CPU_SOURCES})
target_include_directories(horizonstream_ops PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/csrc)
target_compile_options(horizonstream_ops PRIVATE -O3 -fno-math-errno -fno-trapping-math)
target_link_libraries(horizonstream_ops PUBLIC ${TORCH_LIBRARIES})
if(OpenMP_CXX_FOUND)
  # at::parallel_for is header code on `#pragma omp parallel`; without OpenMP it runs serially.
  target_link_libraries(horizonstream_ops PUBLIC OpenMP::OpenMP_CXX)
endif()

add_executable(hs_smoke_test ${CMAKE_CURRENT_SOURCE_DIR}/csrc/tests/smoke_test.cpp)
# --no-as-needed: the test references no symbol of the library; it needs its static
# operator registrations, so the link must be kept.
target_link_libraries(hs_smoke_test PRIVATE -Wl,--no-as-needed horizonstream_ops -Wl,--as-needed ${TORCH_LIBRARIES})
enable_testing()
add_test(NAME smoke COMMAND hs_smoke_test)
