// The fused interaction ops on the CPU: the shared row code of interactions.h, at::parallel_for
// over particles, each row whole and in order (threads_per_row only concerns the CUDA kernels).
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "interactions_args.h"

namespace torchsph_fused {

Rates wcsph_rates_cpu(const at::Tensor& pos, const at::Tensor& vel, const at::Tensor& rho, const at::Tensor& p,
                      const at::Tensor& cs, const at::Tensor& m, const at::Tensor& ptype, const at::Tensor& idx,
                      at::ArrayRef<double> box, at::IntArrayRef periodic, int64_t kernel, double h, int64_t flags,
                      double alpha, double beta, double eps, double delta, double c0, double rho0,
                      at::ArrayRef<double> gravity, double tc_epsilon, int64_t tc_n, double tc_w_dp,
                      int64_t threads_per_row, const std::optional<at::Tensor>& cs_spray, double alpha_spray) {
  TORCH_CHECK(pos.device().is_cpu(), "wcsph_rates_cpu: CPU tensors expected");
  return wcsph_rates_common(
      pos, vel, rho, p, cs, m, ptype, idx, box, periodic, kernel, h, flags, alpha, beta, eps, delta, c0, rho0,
      gravity, TensileArgs{tc_epsilon, tc_n, tc_w_dp}, threads_per_row, cs_spray, SprayArgs{alpha_spray},
      [&](auto dim_tag, auto kernel_tag, const auto& P, const auto& x) {
        constexpr int D = decltype(dim_tag)::value, KT = decltype(kernel_tag)::value;
        dispatch_variant(P.flags, [&](auto kg, auto th, auto kc, auto sp) {
          at::parallel_for(0, P.N, 512, [&](int64_t b, int64_t e) {
            for (int64_t i = b; i < e; ++i)
              wcsph_row<std::decay_t<decltype(P.h)>, D, KT, decltype(kg)::value, decltype(th)::value,
                        decltype(kc)::value, decltype(sp)::value>(i, x.pos, x.vel, x.rho, x.p, x.cs, x.m, x.ptype,
                                                                  x.idx, x.cs_spray, P, x.drho, x.dv, x.de, x.mom);
          });
        });
      });
}

at::Tensor adami_wall_pressure_cpu(const at::Tensor& pos, const at::Tensor& rho, const at::Tensor& p,
                                   const at::Tensor& ptype, const at::Tensor& idx, at::ArrayRef<double> box,
                                   at::IntArrayRef periodic, int64_t kernel, double h, at::ArrayRef<double> gravity,
                                   int64_t threads_per_row) {
  TORCH_CHECK(pos.device().is_cpu(), "adami_wall_pressure_cpu: CPU tensors expected");
  return wall_pressure_common(pos, rho, p, ptype, idx, box, periodic, kernel, h, gravity, threads_per_row,
                              [&](auto dim_tag, auto kernel_tag, const auto& P, const auto& x) {
                                constexpr int D = decltype(dim_tag)::value, KT = decltype(kernel_tag)::value;
                                at::parallel_for(0, P.N, 512, [&](int64_t b, int64_t e) {
                                  for (int64_t i = b; i < e; ++i)
                                    wall_row<std::decay_t<decltype(P.h)>, D, KT>(i, x.pos, x.rho, x.p, x.ptype,
                                                                                 x.idx, P, x.out);
                                });
                              });
}

}  // namespace torchsph_fused

TORCHSPH_LIBRARY_IMPL(TORCHSPH_NS, CPU, m) {
  m.impl("wcsph_rates", &torchsph_fused::wcsph_rates_cpu);
  m.impl("adami_wall_pressure", &torchsph_fused::adami_wall_pressure_cpu);
}
