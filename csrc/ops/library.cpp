// The module entry point of procrustes._C. Loading the library runs the kernels'
// STABLE_TORCH_LIBRARY_IMPL registrations (csrc/ops/cpu, csrc/ops/cuda). The schemas are
// defined once, in Python (procrustes/ops/*.py); the dispatcher accepts kernels registered
// before their schema. The module itself is empty and uses only the limited Python API, so
// the one cp310-abi3 build loads in every CPython from 3.10 on.
#include <Python.h>

PyMODINIT_FUNC PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
