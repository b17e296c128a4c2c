// Host side of the fused interaction ops shared by both devices (interactions_cpu.cpp,
// interactions_cuda.cu): argument checks, Params from the op arguments, the outputs, and the
// dispatch over dtype, dimension and kernel.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>

#include <initializer_list>
#include <optional>
#include <tuple>

#include "interactions.h"

namespace torchsph_fused {

using Rates = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>;  // drho_dt, dv_dt, de_dt, moment

// TensileCorrection's coefficients as op arguments: epsilon, exponent n, W(dp) (1/m^d).
struct TensileArgs {
  double epsilon = 0.0;
  int64_t n = 4;
  double w_dp = 1.0;
};

// The spray model's op arguments: alpha of the extra viscosity (SPRAY_AV; its sound speeds are
// the tensor cs_spray).
struct SprayArgs {
  double alpha = 0.0;
};

template <typename T>
Params<T> make_params(int64_t N, int64_t K, int64_t dim, at::ArrayRef<double> box, at::IntArrayRef periodic,
                      int64_t kernel, double h, int64_t flags, double alpha, double beta, double eps, double delta,
                      double c0, double rho0, at::ArrayRef<double> gravity, const TensileArgs& tc,
                      const SprayArgs& sp) {
  TORCH_CHECK(dim >= 1 && dim <= kMaxDim, "fused interactions: dimension must be 1, 2 or 3");
  TORCH_CHECK(static_cast<int64_t>(box.size()) == dim && static_cast<int64_t>(periodic.size()) == dim,
              "fused interactions: box and periodic need one entry per axis");
  TORCH_CHECK(static_cast<int64_t>(gravity.size()) == dim, "fused interactions: gravity needs one entry per axis");
  TORCH_CHECK(kernel == 0 || kernel == 1, "fused interactions: kernel must be 0 (cubic_spline) or 1 (wendland_c2)");
  TORCH_CHECK(h > 0, "fused interactions: h must be positive");
  TORCH_CHECK((flags & ~int64_t(ALL_FLAGS)) == 0, "fused interactions: unknown flag bits in ", flags);
  if (flags & TENSILE) {
    TORCH_CHECK(tc.w_dp > 0 && std::isfinite(tc.w_dp), "fused interactions: tc_w_dp = W(dp) must be positive, got ",
                tc.w_dp);
    TORCH_CHECK(tc.n >= 1 && tc.n <= 16, "fused interactions: tc_n must be 1 to 16, got ", tc.n);
    TORCH_CHECK(tc.epsilon >= 0, "fused interactions: tc_epsilon must be >= 0, got ", tc.epsilon);
  }
  if (flags & SPRAY_AV) {
    TORCH_CHECK(sp.alpha >= 0 && std::isfinite(sp.alpha), "fused interactions: alpha_spray must be >= 0, got ",
                sp.alpha);
  }
  Params<T> P{};
  P.any_periodic = 0;
  for (int64_t a = 0; a < dim; ++a) {
    P.box[a] = static_cast<T>(box[a]);
    P.periodic[a] = periodic[a] ? 1 : 0;
    P.any_periodic |= P.periodic[a];
    P.g[a] = static_cast<T>(gravity[a]);
    P.dd_hydro[a] = c0 > 0 ? static_cast<T>(rho0 * gravity[a] / (c0 * c0)) : T(0);
  }
  // the same float arithmetic as torchsph.kernels: sigma / h**d as a Python float, cast to T
  const double sigma = kernel_sigma(static_cast<int>(kernel), dim);
  P.h = static_cast<T>(h);
  P.inv_h = static_cast<T>(1.0 / h);
  P.w_norm = static_cast<T>(sigma / std::pow(h, static_cast<double>(dim)));
  P.f_norm = static_cast<T>(sigma / std::pow(h, static_cast<double>(dim + 2)));
  P.flags = static_cast<int>(flags);
  P.alpha = static_cast<T>(alpha);
  P.beta = static_cast<T>(beta);
  P.eps_h2 = static_cast<T>(eps * h * h);
  P.dd_coef = static_cast<T>(2.0 * delta * h * c0);
  P.r2_floor = static_cast<T>(0.01 * h * h);
  P.tc_epsilon = static_cast<T>(tc.epsilon);
  P.tc_inv_w_dp = static_cast<T>(1.0 / tc.w_dp);
  P.tc_n = static_cast<int>(tc.n);
  P.alpha_spray = static_cast<T>(sp.alpha);
  P.N = N;
  P.K = K;
  return P;
}

inline void check_inputs(const at::Tensor& pos, std::initializer_list<const at::Tensor*> fields,
                         const at::Tensor& ptype, const at::Tensor& idx) {
  TORCH_CHECK(pos.dim() == 2, "fused interactions: pos must be (N, dim)");
  const int64_t N = pos.size(0);
  for (const at::Tensor* f : fields) {
    TORCH_CHECK(f->scalar_type() == pos.scalar_type(), "fused interactions: all fields need the dtype of pos");
    TORCH_CHECK(f->size(0) == N, "fused interactions: every field needs N rows");
    TORCH_CHECK(f->device() == pos.device(), "fused interactions: all tensors on one device");
  }
  TORCH_CHECK(ptype.scalar_type() == at::kChar && ptype.numel() == N, "fused interactions: ptype must be (N,) int8");
  TORCH_CHECK(idx.scalar_type() == at::kLong && idx.dim() == 2 && idx.size(0) == N,
              "fused interactions: idx must be (N, K) int64");
  TORCH_CHECK(ptype.device() == pos.device() && idx.device() == pos.device(),
              "fused interactions: all tensors on one device");
}

// Device pointers of the wcsph_rates inputs and outputs.
template <typename T>
struct RatesPtrs {
  const T *pos, *vel, *rho, *p, *cs, *m;
  const int8_t* ptype;
  const int64_t* idx;
  const T* cs_spray;  // nullptr unless flags & SPRAY_AV
  T *drho, *dv, *de;  // de: nullptr unless flags & ENERGY_OUT
  T* mom;             // nullptr unless flags & MOMENT
};

// Device pointers of the adami_wall_pressure inputs and output.
template <typename T>
struct WallPtrs {
  const T *pos, *rho, *p;
  const int8_t* ptype;
  const int64_t* idx;
  T* out;
};

// f(kg_tag, th_tag, kc_tag, sp_tag): the compiled variant of the row code for ``flags`` (see Variant).
template <typename F>
void dispatch_variant(int flags, F&& f) {
  using Y = std::true_type;
  using N = std::false_type;
  switch (variant_of(flags)) {
    case Variant::kPlain: f(N{}, N{}, N{}, N{}); break;
    case Variant::kKG: f(Y{}, N{}, N{}, N{}); break;
    case Variant::kTH: f(N{}, Y{}, N{}, N{}); break;
    case Variant::kAll: f(Y{}, Y{}, Y{}, N{}); break;
    case Variant::kPlainSP: f(N{}, N{}, N{}, Y{}); break;
    case Variant::kKGSP: f(Y{}, N{}, N{}, Y{}); break;
    default: f(Y{}, Y{}, Y{}, Y{}); break;
  }
}

// f(dim_tag, kernel_tag, Params<T>) for the dtype of pos and the dimension and kernel of the call.
template <typename F>
void dispatch_params(const at::Tensor& pos, int64_t K, at::ArrayRef<double> box, at::IntArrayRef periodic,
                     int64_t kernel, double h, int64_t flags, double alpha, double beta, double eps, double delta,
                     double c0, double rho0, at::ArrayRef<double> gravity, const TensileArgs& tc,
                     const SprayArgs& sp, F&& f) {
  const int64_t N = pos.size(0), dim = pos.size(1);
  AT_DISPATCH_FLOATING_TYPES(pos.scalar_type(), "fused_interactions", [&] {
    const Params<scalar_t> P = make_params<scalar_t>(N, K, dim, box, periodic, kernel, h, flags, alpha, beta, eps,
                                                     delta, c0, rho0, gravity, tc, sp);
    torchsph_ext::dispatch_dim(dim, [&](auto dim_tag) {
      if (kernel == 0) f(dim_tag, std::integral_constant<int, 0>{}, P);
      else f(dim_tag, std::integral_constant<int, 1>{}, P);
    });
  });
}

// wcsph_rates for either device: checks, contiguous inputs, outputs (de_dt (N,) when flags has an
// ENERGY_OUT bit, moment (N,) when it has MOMENT, else empty (0,): nothing allocated or written;
// cs_spray (N,) is required with SPRAY_AV and ignored without it); run(dim_tag, kernel_tag,
// Params<T>, RatesPtrs<T>) computes the rates of all N rows.
template <typename Run>
Rates wcsph_rates_common(const at::Tensor& pos_in, const at::Tensor& vel_in, const at::Tensor& rho_in,
                         const at::Tensor& p_in, const at::Tensor& cs_in, const at::Tensor& m_in,
                         const at::Tensor& ptype_in, const at::Tensor& idx_in, at::ArrayRef<double> box,
                         at::IntArrayRef periodic, int64_t kernel, double h, int64_t flags, double alpha,
                         double beta, double eps, double delta, double c0, double rho0,
                         at::ArrayRef<double> gravity, const TensileArgs& tc, int64_t threads_per_row,
                         const std::optional<at::Tensor>& cs_spray_in, const SprayArgs& sp, Run&& run) {
  check_inputs(pos_in, {&vel_in, &rho_in, &p_in, &cs_in, &m_in}, ptype_in, idx_in);
  TORCH_CHECK(valid_threads_per_row(threads_per_row),
              "fused interactions: threads_per_row must be 1, 2, 4, 8 or 16, got ", threads_per_row);
  const bool spray_av = (flags & SPRAY_AV) != 0, moment = (flags & MOMENT) != 0;
  at::Tensor cs_spray;
  if (spray_av) {
    TORCH_CHECK(cs_spray_in.has_value() && cs_spray_in->defined(),
                "fused interactions: flag SPRAY_AV (16384) needs the tensor cs_spray");
    TORCH_CHECK(cs_spray_in->dim() == 1 && cs_spray_in->size(0) == pos_in.size(0),
                "fused interactions: cs_spray must be (N,)");
    check_inputs(pos_in, {&*cs_spray_in}, ptype_in, idx_in);
    cs_spray = cs_spray_in->contiguous();
  }
  const at::Tensor pos = pos_in.contiguous(), vel = vel_in.contiguous(), rho = rho_in.contiguous(),
                   p = p_in.contiguous(), cs = cs_in.contiguous(), m = m_in.contiguous(),
                   ptype = ptype_in.contiguous(), idx = idx_in.contiguous();
  const int64_t N = pos.size(0), dim = pos.size(1);
  const bool energy = (flags & ENERGY_OUT) != 0;
  at::Tensor drho = at::empty({N}, pos.options()), dv = at::empty({N, dim}, pos.options()),
             de = at::empty({energy ? N : 0}, pos.options()), mom = at::empty({moment ? N : 0}, pos.options());
  if (N == 0) return {drho, dv, de, mom};
  dispatch_params(pos, idx.size(1), box, periodic, kernel, h, flags, alpha, beta, eps, delta, c0, rho0, gravity, tc,
                  sp, [&](auto dim_tag, auto kernel_tag, const auto& P) {
                    using T = std::decay_t<decltype(P.h)>;
                    const RatesPtrs<T> ptr{pos.data_ptr<T>(),
                                           vel.data_ptr<T>(),
                                           rho.data_ptr<T>(),
                                           p.data_ptr<T>(),
                                           cs.data_ptr<T>(),
                                           m.data_ptr<T>(),
                                           ptype.data_ptr<int8_t>(),
                                           idx.data_ptr<int64_t>(),
                                           spray_av ? cs_spray.data_ptr<T>() : nullptr,
                                           drho.data_ptr<T>(),
                                           dv.data_ptr<T>(),
                                           energy ? de.data_ptr<T>() : nullptr,
                                           moment ? mom.data_ptr<T>() : nullptr};
                    run(dim_tag, kernel_tag, P, ptr);
                  });
  return {drho, dv, de, mom};
}

// adami_wall_pressure for either device: checks, contiguous inputs, the output; run(dim_tag,
// kernel_tag, Params<T>, WallPtrs<T>) computes p_w of all N rows.
template <typename Run>
at::Tensor wall_pressure_common(const at::Tensor& pos_in, const at::Tensor& rho_in, const at::Tensor& p_in,
                                const at::Tensor& ptype_in, const at::Tensor& idx_in, at::ArrayRef<double> box,
                                at::IntArrayRef periodic, int64_t kernel, double h, at::ArrayRef<double> gravity,
                                int64_t threads_per_row, Run&& run) {
  check_inputs(pos_in, {&rho_in, &p_in}, ptype_in, idx_in);
  TORCH_CHECK(valid_threads_per_row(threads_per_row),
              "fused interactions: threads_per_row must be 1, 2, 4, 8 or 16, got ", threads_per_row);
  const at::Tensor pos = pos_in.contiguous(), rho = rho_in.contiguous(), p = p_in.contiguous(),
                   ptype = ptype_in.contiguous(), idx = idx_in.contiguous();
  at::Tensor out = at::empty({pos.size(0)}, pos.options());
  if (pos.size(0) == 0) return out;
  dispatch_params(pos, idx.size(1), box, periodic, kernel, h, 0, 0, 0, 0, 0, 0, 0, gravity, TensileArgs{},
                  SprayArgs{}, [&](auto dim_tag, auto kernel_tag, const auto& P) {
                    using T = std::decay_t<decltype(P.h)>;
                    const WallPtrs<T> ptr{pos.data_ptr<T>(), rho.data_ptr<T>(), p.data_ptr<T>(),
                                          ptype.data_ptr<int8_t>(), idx.data_ptr<int64_t>(), out.data_ptr<T>()};
                    run(dim_tag, kernel_tag, P, ptr);
                  });
  return out;
}

}  // namespace torchsph_fused
