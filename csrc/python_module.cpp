// The extension is imported as the Python module horizonstream_kernels._C only to run the
// static TORCH_LIBRARY registrations of csrc/ops.cpp and the device files; it has no Python
// functions, only a build fact. Kept apart from ops.cpp so that CMake builds the operators
// as a plain C++ library without Python.
#include <Python.h>

#ifndef HS_WITH_CUDA
#define HS_WITH_CUDA 0
#endif

static struct PyModuleDef hs_module = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};

PyMODINIT_FUNC PyInit__C(void) {
  PyObject* m = PyModule_Create(&hs_module);
  if (m == nullptr) return nullptr;
  PyModule_AddIntConstant(m, "built_with_cuda", HS_WITH_CUDA);
  return m;
}
