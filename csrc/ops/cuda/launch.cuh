// The CUDA launchers' shared pieces: the current stream and device guard through the stable
// shim, grid sizes, a block reduction, and the negative-weight report.
#pragma once

#include <cuda_runtime.h>
#include <torch/csrc/stable/accelerator.h>

#include <cstdint>

#include "../buffers.h"

namespace procrustes {
namespace ops {
namespace cuda {

constexpr int kThreads = 128;  // per block, for the per-item kernels

inline unsigned blocks_for(int64_t n) { return static_cast<unsigned>((n + kThreads - 1) / kThreads); }

inline cudaStream_t current_stream(const Tensor& t) {
  void* stream = nullptr;
  TORCH_ERROR_CODE_CHECK(aoti_torch_get_current_cuda_stream(t.get_device_index(), &stream));
  return static_cast<cudaStream_t>(stream);
}

// Sets the device of `t` as current for the launch (and restores the previous one).
struct DeviceScope {
  torch::stable::accelerator::DeviceGuard guard;
  explicit DeviceScope(const Tensor& t) : guard(t.get_device_index()) {}
};

inline void check_launch(const char* op) {
  const cudaError_t err = cudaGetLastError();
  if (err != cudaSuccess) throw std::runtime_error(std::string(op) + ": CUDA launch failed: " + cudaGetErrorString(err));
}

// Sum over the block, returned to every thread. `buffer` holds blockDim.x doubles and
// blockDim.x is a power of two.
__device__ inline double block_sum(double v, double* buffer) {
  buffer[threadIdx.x] = v;
  __syncthreads();
  for (int stride = blockDim.x / 2; stride > 0; stride >>= 1) {
    if (threadIdx.x < stride) buffer[threadIdx.x] += buffer[threadIdx.x + stride];
    __syncthreads();
  }
  const double total = buffer[0];
  __syncthreads();
  return total;
}

// Maximum over the block, returned to every thread (same buffer contract as block_sum).
__device__ inline double block_max(double v, double* buffer) {
  buffer[threadIdx.x] = v;
  __syncthreads();
  for (int stride = blockDim.x / 2; stride > 0; stride >>= 1) {
    if (threadIdx.x < stride) buffer[threadIdx.x] = fmax(buffer[threadIdx.x], buffer[threadIdx.x + stride]);
    __syncthreads();
  }
  const double largest = buffer[0];
  __syncthreads();
  return largest;
}

// Negative weights raise ValueError on the GPU as on the CPU: kernels set a device flag, and
// the launcher reads it back. That read synchronises the stream, but only when weights were
// passed (without weights there is nothing to check).
class NegativeWeightFlag {
 public:
  NegativeWeightFlag(const Tensor& like, bool needed) : needed_(needed) {
    if (needed_) flag_ = torch::stable::new_zeros(like, {1}, ScalarType::Int);
  }
  int* device_ptr() const { return needed_ ? mutable_data<int>(flag_) : nullptr; }
  void raise_if_set(const char* op) const {
    if (!needed_) return;
    const Tensor host = torch::stable::to(flag_, torch::stable::Device(torch::headeronly::DeviceType::CPU));
    if (*const_data<int>(host) != 0) fail_negative_weight(op);
  }

 private:
  bool needed_;
  Tensor flag_;
};

template <typename T>
__device__ inline void flag_if_negative(const T* w, int64_t n, int* flag) {
  if (w == nullptr || flag == nullptr) return;
  for (int64_t k = 0; k < n; ++k)
    if (w[k] < T(0)) {
      atomicOr(flag, 1);
      return;
    }
}

}  // namespace cuda
}  // namespace ops
}  // namespace procrustes
