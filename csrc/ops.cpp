// Operator schemas of the `procrustes` library, and the Python module entry point.
//
// Ops take flattened batches: the Python wrappers (procrustes/*.py) validate arguments, fold
// any leading batch dims into one and cast half precision to float32. The schemas are
// mirrored in procrustes/_schemas.py for the pure-PyTorch fallback; a test keeps them equal.
//
// The backward ops take every forward input (M; X, Y, weights; the flags) although their kernels
// need only the saved factors: the double backward recomputes the first-order gradient from
// those inputs (procrustes/_registration.py), which is what makes the backward differentiable.
#include <Python.h>
#include <torch/library.h>

TORCH_LIBRARY(procrustes, m) {
  m.def("special_procrustes(Tensor M, bool allow_reflection) -> (Tensor, Tensor)");
  m.def(
      "special_procrustes_backward(Tensor grad_R, Tensor M, Tensor R, Tensor factors, bool allow_reflection) "
      "-> Tensor");
  m.def(
      "kabsch(Tensor X, Tensor Y, Tensor? weights, bool scale, bool allow_reflection) "
      "-> (Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "kabsch_backward(Tensor grad_R, Tensor grad_t, Tensor grad_s, Tensor X, Tensor Y, "
      "Tensor? weights, Tensor R, Tensor s, Tensor factors, bool scale, bool allow_reflection) "
      "-> (Tensor, Tensor, Tensor)");
  // Returns (aligned, rotations, translations, scales, mean, n_iter, converged). Not
  // differentiable itself: procrustes/gpa.py builds the backward modes around it.
  m.def(
      "gpa(Tensor S, Tensor? weights, float tol, int max_iter, bool scale, bool center, bool init_mean) "
      "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)");
  // One Procrustes step of every frame against a fixed (detached) reference: the one_step mode.
  // Returns (aligned, R, t, factors).
  m.def("gpa_step(Tensor S, Tensor? weights, Tensor mean) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def(
      "gpa_step_backward(Tensor grad_aligned, Tensor grad_R, Tensor grad_t, Tensor S, Tensor? weights, "
      "Tensor mean, Tensor R, Tensor factors) -> (Tensor, Tensor)");
}

// `from procrustes import _C` loads this library, which runs the registrations above. The
// module itself is empty: everything is reached through torch.ops.procrustes.
extern "C" PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
