// The op layer's only view of PyTorch: the LibTorch stable ABI (torch/csrc/stable and
// torch/headeronly), so one compiled extension loads in every torch from TORCH_TARGET_VERSION
// on. Nothing here (or in any launcher) may include ATen or c10 headers: `nm` on the built
// library must find no at:: or c10:: symbol (tests/test_abi.py, scripts/check_packaging.sh).
#pragma once

#include <torch/csrc/stable/library.h>
#include <torch/csrc/stable/ops.h>
#include <torch/csrc/stable/tensor.h>
#include <torch/headeronly/core/ScalarType.h>

#include <cstdint>
#include <initializer_list>
#include <optional>
#include <sstream>
#include <stdexcept>
#include <string>
#include <tuple>
#include <vector>

#include "huge_pages.h"

namespace procrustes {
namespace ops {

using torch::stable::Tensor;
using OptionalTensor = std::optional<Tensor>;
using torch::headeronly::ScalarType;

// std::invalid_argument reaches Python as ValueError (std::runtime_error would be a
// RuntimeError), so a direct torch.ops.procrustes.* call fails like the Python API does.
template <typename... Args>
[[noreturn]] void fail(const char* op, const Args&... args) {
  std::ostringstream message;
  message << op << ": ";
  (message << ... << args);
  throw std::invalid_argument(message.str());
}

inline std::string shape_string(const Tensor& t) {
  std::ostringstream s;
  s << "(";
  for (int64_t d = 0; d < t.dim(); ++d) s << (d ? ", " : "") << t.size(d);
  s << (t.dim() == 1 ? ",)" : ")");
  return s.str();
}

inline std::string shape_string(std::initializer_list<int64_t> sizes) {
  std::ostringstream s;
  s << "(";
  int64_t d = 0;
  for (int64_t n : sizes) s << (d++ ? ", " : "") << n;
  s << (sizes.size() == 1 ? ",)" : ")");
  return s.str();
}

inline const char* dtype_name(ScalarType t) {
  switch (t) {
    case ScalarType::Float: return "float32";
    case ScalarType::Double: return "float64";
    case ScalarType::Half: return "float16";
    case ScalarType::BFloat16: return "bfloat16";
    default: return "a non-float dtype";
  }
}

inline bool has_value(const OptionalTensor& t) { return t.has_value() && t->defined(); }

// Calls f with a value of the storage type (float or double) of `dtype`.
template <typename F>
void dispatch_floating(ScalarType dtype, const char* op, F&& f) {
  if (dtype == ScalarType::Float) {
    f(float{});
  } else if (dtype == ScalarType::Double) {
    f(double{});
  } else {
    fail(op, "expected float32 or float64 (the Python API computes half precision in float32); got ",
         dtype_name(dtype));
  }
}

inline Tensor contiguous_as(const Tensor& t, ScalarType dtype) {
  const Tensor typed = t.scalar_type() == dtype ? t : torch::stable::to(t, dtype);
  return torch::stable::contiguous(typed);
}

inline Tensor empty_like_device(const Tensor& like, std::initializer_list<int64_t> sizes,
                                std::optional<ScalarType> dtype = std::nullopt) {
  const std::vector<int64_t> shape(sizes);
  Tensor out = torch::stable::new_empty(like, shape, dtype.has_value() ? dtype : like.scalar_type());
  advise_huge_pages(out);  // every output is written in full right after this
  return out;
}

template <typename T>
const T* const_data(const Tensor& t) {
  return static_cast<const T*>(t.const_data_ptr());
}

template <typename T>
T* mutable_data(const Tensor& t) {
  return static_cast<T*>(t.mutable_data_ptr());
}

template <typename T>
const T* const_data(const OptionalTensor& t) {
  return has_value(t) ? static_cast<const T*>(t->const_data_ptr()) : nullptr;
}

}  // namespace ops
}  // namespace procrustes
