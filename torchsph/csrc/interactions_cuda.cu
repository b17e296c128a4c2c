// The fused interaction ops on CUDA devices: one thread (or a group of threads_per_row
// threads) per neighbour row, over the shared row code of interactions.h.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include "interactions_args.h"

namespace torchsph_fused {

constexpr int kThreads = 128;

// TPR threads per row (1, 2, 4, 8 or 16, a divisor of the warp): lane l of a row's group sums the
// entries l, l + TPR, ... and the group adds its partial sums with warp shuffles; lane 0 writes.
// More threads in flight and coalesced reads of the row: what small N (few rows per SM) needs.
template <typename T>
__device__ __forceinline__ T group_sum(T v, int tpr) {
  for (int off = tpr / 2; off > 0; off >>= 1) v += __shfl_down_sync(0xffffffffu, v, off, tpr);
  return v;
}

template <typename T, int D, int KT, bool KG, bool TH, bool KC, bool SP, int TPR>
__global__ void __launch_bounds__(kThreads) wcsph_kernel(const T* __restrict__ pos, const T* __restrict__ vel,
                                                          const T* __restrict__ rho, const T* __restrict__ p,
                                                          const T* __restrict__ cs, const T* __restrict__ m,
                                                          const int8_t* __restrict__ ptype,
                                                          const int64_t* __restrict__ idx,
                                                          const T* __restrict__ cs_spray, const Params<T> P,
                                                          T* __restrict__ drho, T* __restrict__ dv,
                                                          T* __restrict__ de, T* __restrict__ mom) {
  const int64_t t = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if constexpr (TPR == 1) {
    if (t < P.N)
      wcsph_row<T, D, KT, KG, TH, KC, SP>(t, pos, vel, rho, p, cs, m, ptype, idx, cs_spray, P, drho, dv, de, mom);
  } else {
    const int64_t i = t / TPR;
    const int lane = static_cast<int>(threadIdx.x % TPR);
    const bool in = i < P.N;
    const bool fluid = in && ptype[i] == FLUID;
    RowSums<T, D> S;
    S.zero();
    if (fluid)
      wcsph_row_part<T, D, KT, KG, TH, KC, SP>(i, lane, TPR, pos, vel, rho, p, cs, m, ptype, idx, cs_spray, P, S);
    // every thread of the warp reaches the shuffles (no early return above)
    S.cont = group_sum(S.cont, TPR);
    S.diff = group_sum(S.diff, TPR);
    if (TH) S.de = group_sum(S.de, TPR);
    if (SP) S.mom = group_sum(S.mom, TPR);
#pragma unroll
    for (int a = 0; a < D; ++a) {
      S.acc[a] = group_sum(S.acc[a], TPR);
      if (KG) {
        S.acc_p[a] = group_sum(S.acc_p[a], TPR);
#pragma unroll
        for (int b = 0; b <= a; ++b) S.M[a][b] = group_sum(S.M[a][b], TPR);
      }
      if (KC) {
#pragma unroll
        for (int b = 0; b < D; ++b) S.J[a][b] = group_sum(S.J[a][b], TPR);
      }
    }
    if (lane == 0 && in) {
      if (fluid) wcsph_row_finish<T, D, KG, TH, KC, SP>(i, S, P, drho, dv, de, mom);
      else wall_rates<T, D, TH, SP>(i, P, drho, dv, de, mom);
    }
  }
}

template <typename T, int D, int KT, int TPR>
__global__ void __launch_bounds__(kThreads) wall_kernel(const T* __restrict__ pos, const T* __restrict__ rho,
                                                         const T* __restrict__ p, const int8_t* __restrict__ ptype,
                                                         const int64_t* __restrict__ idx, const Params<T> P,
                                                         T* __restrict__ out) {
  const int64_t t = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if constexpr (TPR == 1) {
    if (t < P.N) wall_row<T, D, KT>(t, pos, rho, p, ptype, idx, P, out);
  } else {
    const int64_t i = t / TPR;
    const int lane = static_cast<int>(threadIdx.x % TPR);
    const bool in = i < P.N;
    const bool wall = in && ptype[i] != FLUID;
    T num = T(0), den = T(0);
    if (wall) wall_row_part<T, D, KT>(i, lane, TPR, pos, rho, p, ptype, idx, P, &num, &den);
    num = group_sum(num, TPR);
    den = group_sum(den, TPR);
    if (lane == 0 && in) out[i] = wall ? (den > T(0) ? num / den : T(0)) : p[i];
  }
}

template <typename F>
void dispatch_tpr(int tpr, F&& f) {
  switch (tpr) {
    case 1: f(std::integral_constant<int, 1>{}); break;
    case 2: f(std::integral_constant<int, 2>{}); break;
    case 4: f(std::integral_constant<int, 4>{}); break;
    case 8: f(std::integral_constant<int, 8>{}); break;
    default: f(std::integral_constant<int, 16>{}); break;
  }
}

Rates wcsph_rates_cuda(const at::Tensor& pos, const at::Tensor& vel, const at::Tensor& rho, const at::Tensor& p,
                       const at::Tensor& cs, const at::Tensor& m, const at::Tensor& ptype, const at::Tensor& idx,
                       at::ArrayRef<double> box, at::IntArrayRef periodic, int64_t kernel, double h, int64_t flags,
                       double alpha, double beta, double eps, double delta, double c0, double rho0,
                       at::ArrayRef<double> gravity, double tc_epsilon, int64_t tc_n, double tc_w_dp,
                       int64_t threads_per_row, const std::optional<at::Tensor>& cs_spray, double alpha_spray) {
  TORCH_CHECK(pos.is_cuda(), "wcsph_rates_cuda: CUDA tensors expected");
  const c10::cuda::CUDAGuard guard(pos.device());
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  return wcsph_rates_common(
      pos, vel, rho, p, cs, m, ptype, idx, box, periodic, kernel, h, flags, alpha, beta, eps, delta, c0, rho0,
      gravity, TensileArgs{tc_epsilon, tc_n, tc_w_dp}, threads_per_row, cs_spray, SprayArgs{alpha_spray},
      [&](auto dim_tag, auto kernel_tag, const auto& P, const auto& x) {
        constexpr int D = decltype(dim_tag)::value, KT = decltype(kernel_tag)::value;
        using T = std::decay_t<decltype(P.h)>;
        const unsigned blocks = static_cast<unsigned>((P.N * threads_per_row + kThreads - 1) / kThreads);
        dispatch_tpr(static_cast<int>(threads_per_row), [&](auto ttag) {
          constexpr int TPR = decltype(ttag)::value;
          dispatch_variant(P.flags, [&](auto kg, auto th, auto kc, auto sp) {
            wcsph_kernel<T, D, KT, decltype(kg)::value, decltype(th)::value, decltype(kc)::value,
                         decltype(sp)::value, TPR><<<blocks, kThreads, 0, stream>>>(
                x.pos, x.vel, x.rho, x.p, x.cs, x.m, x.ptype, x.idx, x.cs_spray, P, x.drho, x.dv, x.de, x.mom);
          });
        });
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
}

at::Tensor adami_wall_pressure_cuda(const at::Tensor& pos, const at::Tensor& rho, const at::Tensor& p,
                                    const at::Tensor& ptype, const at::Tensor& idx, at::ArrayRef<double> box,
                                    at::IntArrayRef periodic, int64_t kernel, double h,
                                    at::ArrayRef<double> gravity, int64_t threads_per_row) {
  TORCH_CHECK(pos.is_cuda(), "adami_wall_pressure_cuda: CUDA tensors expected");
  const c10::cuda::CUDAGuard guard(pos.device());
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  return wall_pressure_common(
      pos, rho, p, ptype, idx, box, periodic, kernel, h, gravity, threads_per_row,
      [&](auto dim_tag, auto kernel_tag, const auto& P, const auto& x) {
        constexpr int D = decltype(dim_tag)::value, KT = decltype(kernel_tag)::value;
        using T = std::decay_t<decltype(P.h)>;
        const unsigned blocks = static_cast<unsigned>((P.N * threads_per_row + kThreads - 1) / kThreads);
        dispatch_tpr(static_cast<int>(threads_per_row), [&](auto ttag) {
          constexpr int TPR = decltype(ttag)::value;
          wall_kernel<T, D, KT, TPR><<<blocks, kThreads, 0, stream>>>(x.pos, x.rho, x.p, x.ptype, x.idx, P, x.out);
        });
        C10_CUDA_KERNEL_LAUNCH_CHECK();
      });
}

}  // namespace torchsph_fused

TORCHSPH_LIBRARY_IMPL(TORCHSPH_NS, CUDA, m) {
  m.impl("wcsph_rates", &torchsph_fused::wcsph_rates_cuda);
  m.impl("adami_wall_pressure", &torchsph_fused::adami_wall_pressure_cuda);
}
