"""Operator schemas, mirrored from csrc/ops.cpp for the pure-PyTorch fallback.

tests/test_backend.py checks that the C++ registrations match these strings.
"""

NAMESPACE = "procrustes"

SCHEMAS = {
    "special_procrustes": "special_procrustes(Tensor M, bool allow_reflection) -> (Tensor, Tensor)",
    "special_procrustes_backward": (
        "special_procrustes_backward(Tensor grad_R, Tensor M, Tensor R, Tensor factors, bool allow_reflection) "
        "-> Tensor"
    ),
    "kabsch": (
        "kabsch(Tensor X, Tensor Y, Tensor? weights, bool scale, bool allow_reflection) "
        "-> (Tensor, Tensor, Tensor, Tensor)"
    ),
    "kabsch_backward": (
        "kabsch_backward(Tensor grad_R, Tensor grad_t, Tensor grad_s, Tensor X, Tensor Y, "
        "Tensor? weights, Tensor R, Tensor s, Tensor factors, bool scale, bool allow_reflection) "
        "-> (Tensor, Tensor, Tensor)"
    ),
    "gpa": (
        "gpa(Tensor S, Tensor? weights, float tol, int max_iter, bool scale, bool center, bool init_mean) "
        "-> (Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor)"
    ),
    "gpa_step": "gpa_step(Tensor S, Tensor? weights, Tensor mean) -> (Tensor, Tensor, Tensor, Tensor)",
    "gpa_step_backward": (
        "gpa_step_backward(Tensor grad_aligned, Tensor grad_R, Tensor grad_t, Tensor S, Tensor? weights, "
        "Tensor mean, Tensor R, Tensor factors) -> (Tensor, Tensor)"
    ),
}
