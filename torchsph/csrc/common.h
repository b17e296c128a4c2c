// What every torchsph extension source shares: the host/device function qualifier, the op
// namespace of the build, and small math and dispatch helpers. Needs no torch header, so the
// kernel headers built on it (neighbors.h, interactions.h) compile alone.
//
// Two builds exist per op (torchsph/extensions.py): CPU + CUDA (schema, <op>_cpu.cpp,
// <op>_cuda.cu; op namespace torchsph) and CPU only (schema, <op>_cpu.cpp, compiled with
// -DTORCHSPH_CPU_ONLY; op namespace torchsph_cpu), so that both can be loaded in one process.
// Kernel headers are compiled by g++ (TSPH_HD = inline) and by nvcc (__host__ __device__): the CPU
// build runs the very per-particle code the GPU runs.
#pragma once

#include <cmath>
#include <cstdint>
#include <type_traits>

#ifdef __CUDACC__
#define TSPH_HD __host__ __device__ __forceinline__
#else
#define TSPH_HD inline
#endif

#ifdef TORCHSPH_CPU_ONLY
#define TORCHSPH_NS torchsph_cpu
#else
#define TORCHSPH_NS torchsph
#endif
// TORCH_LIBRARY_* paste their namespace token: one more level expands TORCHSPH_NS first.
#define TORCHSPH_LIBRARY_FRAGMENT(ns, m) TORCH_LIBRARY_FRAGMENT(ns, m)
#define TORCHSPH_LIBRARY_IMPL(ns, key, m) TORCH_LIBRARY_IMPL(ns, key, m)

namespace torchsph_ext {

constexpr int kMaxDim = 3;

TSPH_HD float t_floor(float x) { return floorf(x); }
TSPH_HD double t_floor(double x) { return floor(x); }
TSPH_HD float t_rint(float x) { return rintf(x); }  // half to even, like torch.round
TSPH_HD double t_rint(double x) { return rint(x); }
TSPH_HD float t_sqrt(float x) { return sqrtf(x); }
TSPH_HD double t_sqrt(double x) { return sqrt(x); }

// f(std::integral_constant<int, D>{}) for the run-time dimension dim = 1, 2 or 3.
template <typename F>
void dispatch_dim(int64_t dim, F&& f) {
  if (dim == 1) f(std::integral_constant<int, 1>{});
  else if (dim == 2) f(std::integral_constant<int, 2>{});
  else f(std::integral_constant<int, 3>{});
}

}  // namespace torchsph_ext
