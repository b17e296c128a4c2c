// Fused interaction kernels: every weakly-compressible pair term of one particle in one pass over
// its neighbour row (gather formulation: each particle sums its own row, so no atomics are
// needed and the result is deterministic).
//
// The per-particle arithmetic lives in host/device functions shared by the CUDA kernels and the
// CPU implementation (at::parallel_for over particles), so the CPU build (-DTORCHSPH_CPU_ONLY,
// compiled as plain C++) runs -- and the CPU tests check -- the very code the GPU runs.
//
// Formulas (torchsph/terms.py and torchsph/walls.py; i the row, j a neighbour, r_ij = x_i - x_j
// (minimum image on periodic axes), v_ij = v_i - v_j, F_ij = (1/r) dW/dr, grad_i W_ij = F_ij r_ij):
//   Continuity          drho_i +=  m_j F v_ij.r_ij
//   PressureGradient    dv_i   += -m_j (p_i/rho_i^2 + p_j/rho_j^2) F r_ij
//   ArtificialViscosity dv_i   += -m_j Pi_ij F r_ij, Pi_ij = (-alpha c_ij mu + beta mu^2)/rho_ij,
//                       mu = min(h v_ij.r_ij/(r^2 + eps h^2), 0); fluid j only unless AV_WALLS
//   DensityDiffusion    drho_i += 2 delta h c0 (rho_j - rho_i + rho0 g.r_ij/c0^2) (-F r^2)/(r^2 + 0.01 h^2)
//                                  m_j/rho_j, fluid i and j only; DD_LOCAL: (rho_i + rho_j) g.r_ij /
//                                  (c_i^2 + c_j^2) in place of rho0 g.r_ij/c0^2
//   Adami walls         p_w = sum_f W (p_f + rho_f g.r_wf) / sum_f W over fluid neighbours f
// Kernels exactly as torchsph/kernels.py (support 2h, tails within TAIL of the edge zeroed).
#include <ATen/ATen.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <tuple>

#ifndef TORCHSPH_CPU_ONLY
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#define TSPH_HD __host__ __device__ __forceinline__
#define TORCHSPH_NS torchsph
#else
#define TSPH_HD inline
#define TORCHSPH_NS torchsph_cpu
#endif
#define TORCHSPH_LIBRARY_IMPL(ns, key, m) TORCH_LIBRARY_IMPL(ns, key, m)

namespace torchsph_fused {

constexpr int kMaxDim = 3;
constexpr double kTail = 1e-6;  // torchsph.kernels.TAIL
constexpr int CONTINUITY = 1, PRESSURE = 2, AV = 4, AV_WALLS = 8, DD = 16, DD_HYDRO = 32, KGC = 64,
              DD_LOCAL = 128;
constexpr double kMinMoment = 0.9;  // torchsph.terms.kernel_gradient_correction min_moment
constexpr int FLUID = 0;

template <typename T>
struct Params {
  T box[kMaxDim];
  int periodic[kMaxDim];
  int any_periodic;
  T h, inv_h;
  T w_norm, f_norm;  // sigma / h^d, sigma / h^(d+2)
  int flags;
  T alpha, beta, eps_h2, dd_coef, dd_hydro[kMaxDim];  // dd_hydro = rho0 g / c0^2
  T g[kMaxDim];
  T r2_floor;  // 0.01 h^2
  int64_t N, K;
};

TSPH_HD float t_rint(float x) { return rintf(x); }
TSPH_HD double t_rint(double x) { return rint(x); }
TSPH_HD float t_sqrt(float x) { return sqrtf(x); }
TSPH_HD double t_sqrt(double x) { return sqrt(x); }

template <typename T>
TSPH_HD T edge(T x) { return x > T(kTail) ? x : T(0); }

// W and F = (1/r) dW/dr for kernel KT (0 cubic spline, 1 Wendland C2), dimension D.
template <typename T, int D, int KT>
TSPH_HD void kernel_wf(T r, const Params<T>& P, T* w, T* f) {
  const T q = r * P.inv_h;
  if (KT == 0) {
    const T a = edge(T(2) - q), b = edge(T(1) - q);
    *w = P.w_norm * (T(0.25) * a * a * a - b * b * b);
    const T inner = T(-3) + T(2.25) * q;
    const T qc = q > T(1) ? q : T(1);
    const T outer = T(-0.75) * a * a / qc;
    *f = P.f_norm * (q < T(1) ? inner : outer);
  } else {
    const T t = edge(T(1) - T(0.5) * q);
    if (D == 1) {
      *w = P.w_norm * t * t * t * (T(1.5) * q + T(1));
      *f = P.f_norm * T(-3) * t * t;
    } else {
      const T t3 = t * t * t;
      *w = P.w_norm * t3 * t * (T(2) * q + T(1));
      *f = P.f_norm * T(-5) * t3;
    }
  }
}

template <typename T, int D>
TSPH_HD void displacement(const T* pos, int64_t i, int64_t j, const Params<T>& P, T* d, T* r2) {
  T s = 0;
#pragma unroll
  for (int a = 0; a < D; ++a) {
    T x = pos[i * D + a] - pos[j * D + a];
    if (P.any_periodic && P.periodic[a]) x = x - P.box[a] * t_rint(x / P.box[a]);
    d[a] = x;
    s += x * x;
  }
  *r2 = s;
}

// L = M^-1 applied to a (in place) for the symmetric D x D moment matrix M (lower triangle
// filled), when tr(M)/D >= kMinMoment and det(M) > 0; a is left as it is otherwise (L = I).
template <typename T, int D>
TSPH_HD void apply_kgc(const T (&M)[D][D], T* a) {
  T tr = 0;
#pragma unroll
  for (int k = 0; k < D; ++k) tr += M[k][k];
  if (!(tr >= T(kMinMoment) * T(D))) return;
  if constexpr (D == 1) {
    if (M[0][0] > T(0)) a[0] = a[0] / M[0][0];
  } else if constexpr (D == 2) {
    const T xx = M[0][0], xy = M[1][0], yy = M[1][1];
    const T det = xx * yy - xy * xy;
    if (!(det > T(0))) return;
    const T ax = a[0], ay = a[1];
    a[0] = (yy * ax - xy * ay) / det;
    a[1] = (-xy * ax + xx * ay) / det;
  } else {
    const T xx = M[0][0], yx = M[1][0], yy = M[1][1], zx = M[2][0], zy = M[2][1], zz = M[2][2];
    const T c00 = yy * zz - zy * zy, c01 = zy * zx - yx * zz, c02 = yx * zy - yy * zx;
    const T c11 = xx * zz - zx * zx, c12 = yx * zx - xx * zy, c22 = xx * yy - yx * yx;
    const T det = xx * c00 + yx * c01 + zx * c02;
    if (!(det > T(0))) return;
    const T ax = a[0], ay = a[1], az = a[2];
    a[0] = (c00 * ax + c01 * ay + c02 * az) / det;
    a[1] = (c01 * ax + c11 * ay + c12 * az) / det;
    a[2] = (c02 * ax + c12 * ay + c22 * az) / det;
  }
}

// Partial sums of one neighbour row (or of a strided part of it: entries first, first + stride, ...).
template <typename T, int D>
struct RowSums {
  T cont, diff, acc[D], acc_p[D], M[D][D];
  TSPH_HD void zero() {
    cont = diff = T(0);
#pragma unroll
    for (int a = 0; a < D; ++a) {
      acc[a] = acc_p[a] = T(0);
#pragma unroll
      for (int b = 0; b < D; ++b) M[a][b] = T(0);
    }
  }
};

// Rates of particle i. KG: kernel-gradient-corrected pressure term (flag KGC; Bonet & Lok 1999).
// wcsph_row_part adds the row entries first, first + stride, ... to S (stride 1: the whole row,
// what the CPU build and the one-thread-per-row kernel do); wcsph_row_finish turns complete sums
// into the rates.
template <typename T, int D, int KT, bool KG>
TSPH_HD void wcsph_row_part(int64_t i, int64_t first, int64_t stride, const T* __restrict__ pos,
                            const T* __restrict__ vel, const T* __restrict__ rho, const T* __restrict__ p,
                            const T* __restrict__ cs, const T* __restrict__ m, const int8_t* __restrict__ ptype,
                            const int64_t* __restrict__ idx, const Params<T>& P, RowSums<T, D>& S) {
  const int flags = P.flags;
  const T rho_i = rho[i], p_i = p[i], cs_i = cs[i];
  const T pi_i = p_i / (rho_i * rho_i);
  T v_i[D];
#pragma unroll
  for (int a = 0; a < D; ++a) v_i[a] = vel[i * D + a];
  const int64_t* row = idx + i * P.K;
  for (int64_t k = first; k < P.K; k += stride) {
    const int64_t j = row[k];
    if (j >= P.N) break;  // rows are compact: the sentinel follows the last neighbour
    T d[D], r2;
    displacement<T, D>(pos, i, j, P, d, &r2);
    const T r = t_sqrt(r2);
    T w, F;
    kernel_wf<T, D, KT>(r, P, &w, &F);
    (void)w;
    const T m_j = m[j], rho_j = rho[j];
    T vr = 0;
#pragma unroll
    for (int a = 0; a < D; ++a) vr += (v_i[a] - vel[j * D + a]) * d[a];
    const bool fluid_j = ptype[j] == FLUID;
    if (flags & CONTINUITY) S.cont += m_j * F * vr;
    T coef = 0;  // pair coefficient of -F r_ij in dv_i
    if (flags & PRESSURE) {
      const T cp = m_j * (pi_i + p[j] / (rho_j * rho_j)) * F;
      if (KG) {
#pragma unroll
        for (int a = 0; a < D; ++a) S.acc_p[a] -= cp * d[a];
        const T wv = -(m_j / rho_j) * F;
#pragma unroll
        for (int a = 0; a < D; ++a)
#pragma unroll
          for (int b = 0; b <= a; ++b) S.M[a][b] += wv * d[a] * d[b];
      } else {
        coef += cp;
      }
    }
    if ((flags & AV) && (fluid_j || (flags & AV_WALLS))) {
      T mu = P.h * vr / (r2 + P.eps_h2);
      mu = mu < T(0) ? mu : T(0);
      const T c_ij = T(0.5) * (cs_i + cs[j]);
      const T rho_ij = T(0.5) * (rho_i + rho_j);
      const T pi_ij = (-P.alpha * c_ij * mu + P.beta * mu * mu) / rho_ij;
      coef += m_j * pi_ij * F;
    }
#pragma unroll
    for (int a = 0; a < D; ++a) S.acc[a] -= coef * d[a];
    if ((flags & DD) && fluid_j) {
      T drho = rho_j - rho_i;
      if (flags & DD_LOCAL) {  // rho_ij g.r_ij / c_ij^2 (DensityDiffusion hydrostatic="local")
        T gr = 0;
#pragma unroll
        for (int a = 0; a < D; ++a) gr += d[a] * P.g[a];
        const T c_j = cs[j];
        drho += gr * ((rho_i + rho_j) / (cs_i * cs_i + c_j * c_j));
      } else if (flags & DD_HYDRO) {  // rho0 g.r_ij / c0^2 (hydrostatic="linear")
        T gr = 0;
#pragma unroll
        for (int a = 0; a < D; ++a) gr += d[a] * P.dd_hydro[a];
        drho += gr;
      }
      S.diff += drho * (-F * r2) / (r2 + P.r2_floor) * m_j / rho_j;
    }
  }
}

template <typename T, int D, bool KG>
TSPH_HD void wcsph_row_finish(int64_t i, RowSums<T, D>& S, const Params<T>& P, T* __restrict__ drho_out,
                              T* __restrict__ dv_out) {
  drho_out[i] = S.cont + P.dd_coef * S.diff;
  if (KG) apply_kgc<T, D>(S.M, S.acc_p);
#pragma unroll
  for (int a = 0; a < D; ++a) dv_out[i * D + a] = S.acc[a] + S.acc_p[a];
}

template <typename T, int D>
TSPH_HD void wall_rates(int64_t i, T* __restrict__ drho_out, T* __restrict__ dv_out) {
  // walls do not move: their rates are never used (Solver.advance masks them)
  drho_out[i] = T(0);
#pragma unroll
  for (int a = 0; a < D; ++a) dv_out[i * D + a] = T(0);
}

template <typename T, int D, int KT, bool KG>
TSPH_HD void wcsph_row(int64_t i, const T* __restrict__ pos, const T* __restrict__ vel, const T* __restrict__ rho,
                       const T* __restrict__ p, const T* __restrict__ cs, const T* __restrict__ m,
                       const int8_t* __restrict__ ptype, const int64_t* __restrict__ idx, const Params<T>& P,
                       T* __restrict__ drho_out, T* __restrict__ dv_out) {
  if (ptype[i] != FLUID) {
    wall_rates<T, D>(i, drho_out, dv_out);
    return;
  }
  RowSums<T, D> S;
  S.zero();
  wcsph_row_part<T, D, KT, KG>(i, 0, 1, pos, vel, rho, p, cs, m, ptype, idx, P, S);
  wcsph_row_finish<T, D, KG>(i, S, P, drho_out, dv_out);
}

template <typename T, int D, int KT>
TSPH_HD void wall_row_part(int64_t i, int64_t first, int64_t stride, const T* __restrict__ pos,
                           const T* __restrict__ rho, const T* __restrict__ p, const int8_t* __restrict__ ptype,
                           const int64_t* __restrict__ idx, const Params<T>& P, T* num_out, T* den_out) {
  T num = 0, den = 0;
  const int64_t* row = idx + i * P.K;
  for (int64_t k = first; k < P.K; k += stride) {
    const int64_t j = row[k];
    if (j >= P.N) break;
    if (ptype[j] != FLUID) continue;
    T d[D], r2;
    displacement<T, D>(pos, i, j, P, d, &r2);
    T w, F;
    kernel_wf<T, D, KT>(t_sqrt(r2), P, &w, &F);
    (void)F;
    T gr = 0;
#pragma unroll
    for (int a = 0; a < D; ++a) gr += d[a] * P.g[a];
    num += w * (p[j] + rho[j] * gr);
    den += w;
  }
  *num_out = num;
  *den_out = den;
}

template <typename T, int D, int KT>
TSPH_HD void wall_row(int64_t i, const T* __restrict__ pos, const T* __restrict__ rho, const T* __restrict__ p,
                      const int8_t* __restrict__ ptype, const int64_t* __restrict__ idx, const Params<T>& P,
                      T* __restrict__ out) {
  if (ptype[i] == FLUID) {
    out[i] = p[i];
    return;
  }
  T num, den;
  wall_row_part<T, D, KT>(i, 0, 1, pos, rho, p, ptype, idx, P, &num, &den);
  out[i] = den > T(0) ? num / den : T(0);
}

// -- argument handling --------------------------------------------------------------------
inline double kernel_sigma(int kt, int64_t dim) {
  const double pi = 3.14159265358979323846;
  if (kt == 0) return dim == 1 ? 2.0 / 3.0 : dim == 2 ? 10.0 / (7.0 * pi) : 1.0 / pi;
  return dim == 1 ? 5.0 / 8.0 : dim == 2 ? 7.0 / (4.0 * pi) : 21.0 / (16.0 * pi);
}

template <typename T>
Params<T> make_params(int64_t N, int64_t K, int64_t dim, at::ArrayRef<double> box, at::IntArrayRef periodic,
                      int64_t kernel, double h, int64_t flags, double alpha, double beta, double eps, double delta,
                      double c0, double rho0, at::ArrayRef<double> gravity) {
  TORCH_CHECK(dim >= 1 && dim <= kMaxDim, "fused interactions: dimension must be 1, 2 or 3");
  TORCH_CHECK(static_cast<int64_t>(box.size()) == dim && static_cast<int64_t>(periodic.size()) == dim,
              "fused interactions: box and periodic need one entry per axis");
  TORCH_CHECK(static_cast<int64_t>(gravity.size()) == dim, "fused interactions: gravity needs one entry per axis");
  TORCH_CHECK(kernel == 0 || kernel == 1, "fused interactions: kernel must be 0 (cubic_spline) or 1 (wendland_c2)");
  TORCH_CHECK(h > 0, "fused interactions: h must be positive");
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
  P.N = N;
  P.K = K;
  return P;
}

void check_inputs(const at::Tensor& pos, std::initializer_list<const at::Tensor*> fields, const at::Tensor& ptype,
                  const at::Tensor& idx) {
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

template <typename F>
void dispatch_dim_kernel(int64_t dim, int64_t kernel, F&& f) {
  auto with_kernel = [&](auto dtag) {
    if (kernel == 0) f(dtag, std::integral_constant<int, 0>{});
    else f(dtag, std::integral_constant<int, 1>{});
  };
  if (dim == 1) with_kernel(std::integral_constant<int, 1>{});
  else if (dim == 2) with_kernel(std::integral_constant<int, 2>{});
  else with_kernel(std::integral_constant<int, 3>{});
}

using Rates = std::tuple<at::Tensor, at::Tensor>;

// -- CPU ------------------------------------------------------------------------------------
Rates wcsph_rates_cpu(const at::Tensor& pos_in, const at::Tensor& vel_in, const at::Tensor& rho_in,
                      const at::Tensor& p_in, const at::Tensor& cs_in, const at::Tensor& m_in,
                      const at::Tensor& ptype_in, const at::Tensor& idx_in, at::ArrayRef<double> box,
                      at::IntArrayRef periodic, int64_t kernel, double h, int64_t flags, double alpha, double beta,
                      double eps, double delta, double c0, double rho0, at::ArrayRef<double> gravity) {
  check_inputs(pos_in, {&vel_in, &rho_in, &p_in, &cs_in, &m_in}, ptype_in, idx_in);
  const at::Tensor pos = pos_in.contiguous(), vel = vel_in.contiguous(), rho = rho_in.contiguous(),
                   p = p_in.contiguous(), cs = cs_in.contiguous(), m = m_in.contiguous(),
                   ptype = ptype_in.contiguous(), idx = idx_in.contiguous();
  const int64_t N = pos.size(0), dim = pos.size(1), K = idx.size(1);
  at::Tensor drho = at::empty({N}, pos.options()), dv = at::empty({N, dim}, pos.options());
  AT_DISPATCH_FLOATING_TYPES(pos.scalar_type(), "wcsph_rates_cpu", [&] {
    using T = scalar_t;
    const Params<T> P = make_params<T>(N, K, dim, box, periodic, kernel, h, flags, alpha, beta, eps, delta, c0,
                                       rho0, gravity);
    dispatch_dim_kernel(dim, kernel, [&](auto dtag, auto ktag) {
      constexpr int D = decltype(dtag)::value, KT = decltype(ktag)::value;
      auto rows = [&](auto kg) {
        at::parallel_for(0, N, 512, [&](int64_t b, int64_t e) {
          for (int64_t i = b; i < e; ++i)
            wcsph_row<T, D, KT, decltype(kg)::value>(i, pos.data_ptr<T>(), vel.data_ptr<T>(), rho.data_ptr<T>(),
                                                     p.data_ptr<T>(), cs.data_ptr<T>(), m.data_ptr<T>(),
                                                     ptype.data_ptr<int8_t>(), idx.data_ptr<int64_t>(), P,
                                                     drho.data_ptr<T>(), dv.data_ptr<T>());
        });
      };
      if (P.flags & KGC) rows(std::true_type{});
      else rows(std::false_type{});
    });
  });
  return {drho, dv};
}

at::Tensor adami_wall_pressure_cpu(const at::Tensor& pos_in, const at::Tensor& rho_in, const at::Tensor& p_in,
                                   const at::Tensor& ptype_in, const at::Tensor& idx_in, at::ArrayRef<double> box,
                                   at::IntArrayRef periodic, int64_t kernel, double h,
                                   at::ArrayRef<double> gravity) {
  check_inputs(pos_in, {&rho_in, &p_in}, ptype_in, idx_in);
  const at::Tensor pos = pos_in.contiguous(), rho = rho_in.contiguous(), p = p_in.contiguous(),
                   ptype = ptype_in.contiguous(), idx = idx_in.contiguous();
  const int64_t N = pos.size(0), dim = pos.size(1), K = idx.size(1);
  at::Tensor out = at::empty({N}, pos.options());
  AT_DISPATCH_FLOATING_TYPES(pos.scalar_type(), "adami_wall_pressure_cpu", [&] {
    using T = scalar_t;
    const Params<T> P = make_params<T>(N, K, dim, box, periodic, kernel, h, 0, 0, 0, 0, 0, 0, 0, gravity);
    dispatch_dim_kernel(dim, kernel, [&](auto dtag, auto ktag) {
      constexpr int D = decltype(dtag)::value, KT = decltype(ktag)::value;
      at::parallel_for(0, N, 512, [&](int64_t b, int64_t e) {
        for (int64_t i = b; i < e; ++i)
          wall_row<T, D, KT>(i, pos.data_ptr<T>(), rho.data_ptr<T>(), p.data_ptr<T>(), ptype.data_ptr<int8_t>(),
                             idx.data_ptr<int64_t>(), P, out.data_ptr<T>());
      });
    });
  });
  return out;
}

// -- CUDA -----------------------------------------------------------------------------------
#ifndef TORCHSPH_CPU_ONLY
constexpr int kThreads = 128;
constexpr int kDefaultTPR[4] = {1, 1, 1, 1};  // by dimension; $TORCHSPH_FUSED_TPR overrides

// TPR threads per row (1, 2, 4, 8 or 16, a divisor of the warp): lane l of a row's group sums the
// entries l, l + TPR, ... and the group adds its partial sums with warp shuffles; lane 0 writes.
// More threads in flight and coalesced reads of the row: what small N (few rows per SM) needs.
template <typename T>
__device__ __forceinline__ T group_sum(T v, int tpr) {
  for (int off = tpr / 2; off > 0; off >>= 1) v += __shfl_down_sync(0xffffffffu, v, off, tpr);
  return v;
}

template <typename T, int D, int KT, bool KG, int TPR>
__global__ void __launch_bounds__(kThreads) wcsph_kernel(const T* __restrict__ pos, const T* __restrict__ vel,
                                                          const T* __restrict__ rho, const T* __restrict__ p,
                                                          const T* __restrict__ cs, const T* __restrict__ m,
                                                          const int8_t* __restrict__ ptype,
                                                          const int64_t* __restrict__ idx, const Params<T> P,
                                                          T* __restrict__ drho, T* __restrict__ dv) {
  const int64_t t = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if constexpr (TPR == 1) {
    if (t < P.N) wcsph_row<T, D, KT, KG>(t, pos, vel, rho, p, cs, m, ptype, idx, P, drho, dv);
  } else {
    const int64_t i = t / TPR;
    const int lane = static_cast<int>(threadIdx.x % TPR);
    const bool in = i < P.N;
    const bool fluid = in && ptype[i] == FLUID;
    RowSums<T, D> S;
    S.zero();
    if (fluid) wcsph_row_part<T, D, KT, KG>(i, lane, TPR, pos, vel, rho, p, cs, m, ptype, idx, P, S);
    // every thread of the warp reaches the shuffles (no early return above)
    S.cont = group_sum(S.cont, TPR);
    S.diff = group_sum(S.diff, TPR);
#pragma unroll
    for (int a = 0; a < D; ++a) {
      S.acc[a] = group_sum(S.acc[a], TPR);
      if (KG) {
        S.acc_p[a] = group_sum(S.acc_p[a], TPR);
#pragma unroll
        for (int b = 0; b <= a; ++b) S.M[a][b] = group_sum(S.M[a][b], TPR);
      }
    }
    if (lane == 0 && in) {
      if (fluid) wcsph_row_finish<T, D, KG>(i, S, P, drho, dv);
      else wall_rates<T, D>(i, drho, dv);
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

// Threads per row: $TORCHSPH_FUSED_TPR (1, 2, 4, 8, 16) when set, else the default for the
// dimension (read at every launch, i.e. at capture time under CUDA graphs).
inline int threads_per_row(int64_t dim) {
  const char* env = std::getenv("TORCHSPH_FUSED_TPR");
  if (env != nullptr && env[0] != '\0') {
    const int v = std::atoi(env);
    TORCH_CHECK(v == 1 || v == 2 || v == 4 || v == 8 || v == 16,
                "TORCHSPH_FUSED_TPR must be 1, 2, 4, 8 or 16, got '", env, "'");
    return v;
  }
  return kDefaultTPR[dim];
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

Rates wcsph_rates_cuda(const at::Tensor& pos_in, const at::Tensor& vel_in, const at::Tensor& rho_in,
                       const at::Tensor& p_in, const at::Tensor& cs_in, const at::Tensor& m_in,
                       const at::Tensor& ptype_in, const at::Tensor& idx_in, at::ArrayRef<double> box,
                       at::IntArrayRef periodic, int64_t kernel, double h, int64_t flags, double alpha, double beta,
                       double eps, double delta, double c0, double rho0, at::ArrayRef<double> gravity) {
  check_inputs(pos_in, {&vel_in, &rho_in, &p_in, &cs_in, &m_in}, ptype_in, idx_in);
  TORCH_CHECK(pos_in.is_cuda(), "wcsph_rates_cuda: CUDA tensors expected");
  const c10::cuda::CUDAGuard guard(pos_in.device());
  const at::Tensor pos = pos_in.contiguous(), vel = vel_in.contiguous(), rho = rho_in.contiguous(),
                   p = p_in.contiguous(), cs = cs_in.contiguous(), m = m_in.contiguous(),
                   ptype = ptype_in.contiguous(), idx = idx_in.contiguous();
  const int64_t N = pos.size(0), dim = pos.size(1), K = idx.size(1);
  at::Tensor drho = at::empty({N}, pos.options()), dv = at::empty({N, dim}, pos.options());
  if (N == 0) return {drho, dv};
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  const int tpr = threads_per_row(dim);
  const unsigned blocks = static_cast<unsigned>((N * tpr + kThreads - 1) / kThreads);
  AT_DISPATCH_FLOATING_TYPES(pos.scalar_type(), "wcsph_rates_cuda", [&] {
    using T = scalar_t;
    const Params<T> P = make_params<T>(N, K, dim, box, periodic, kernel, h, flags, alpha, beta, eps, delta, c0,
                                       rho0, gravity);
    dispatch_dim_kernel(dim, kernel, [&](auto dtag, auto ktag) {
      constexpr int D = decltype(dtag)::value, KT = decltype(ktag)::value;
      dispatch_tpr(tpr, [&](auto ttag) {
        constexpr int TPR = decltype(ttag)::value;
        auto launch = [&](auto kg) {
          wcsph_kernel<T, D, KT, decltype(kg)::value, TPR><<<blocks, kThreads, 0, stream>>>(
              pos.data_ptr<T>(), vel.data_ptr<T>(), rho.data_ptr<T>(), p.data_ptr<T>(), cs.data_ptr<T>(),
              m.data_ptr<T>(), ptype.data_ptr<int8_t>(), idx.data_ptr<int64_t>(), P, drho.data_ptr<T>(),
              dv.data_ptr<T>());
        };
        if (P.flags & KGC) launch(std::true_type{});
        else launch(std::false_type{});
      });
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return {drho, dv};
}

at::Tensor adami_wall_pressure_cuda(const at::Tensor& pos_in, const at::Tensor& rho_in, const at::Tensor& p_in,
                                    const at::Tensor& ptype_in, const at::Tensor& idx_in, at::ArrayRef<double> box,
                                    at::IntArrayRef periodic, int64_t kernel, double h,
                                    at::ArrayRef<double> gravity) {
  check_inputs(pos_in, {&rho_in, &p_in}, ptype_in, idx_in);
  TORCH_CHECK(pos_in.is_cuda(), "adami_wall_pressure_cuda: CUDA tensors expected");
  const c10::cuda::CUDAGuard guard(pos_in.device());
  const at::Tensor pos = pos_in.contiguous(), rho = rho_in.contiguous(), p = p_in.contiguous(),
                   ptype = ptype_in.contiguous(), idx = idx_in.contiguous();
  const int64_t N = pos.size(0), dim = pos.size(1), K = idx.size(1);
  at::Tensor out = at::empty({N}, pos.options());
  if (N == 0) return out;
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  const int tpr = threads_per_row(dim);
  const unsigned blocks = static_cast<unsigned>((N * tpr + kThreads - 1) / kThreads);
  AT_DISPATCH_FLOATING_TYPES(pos.scalar_type(), "adami_wall_pressure_cuda", [&] {
    using T = scalar_t;
    const Params<T> P = make_params<T>(N, K, dim, box, periodic, kernel, h, 0, 0, 0, 0, 0, 0, 0, gravity);
    dispatch_dim_kernel(dim, kernel, [&](auto dtag, auto ktag) {
      constexpr int D = decltype(dtag)::value, KT = decltype(ktag)::value;
      dispatch_tpr(tpr, [&](auto ttag) {
        constexpr int TPR = decltype(ttag)::value;
        wall_kernel<T, D, KT, TPR><<<blocks, kThreads, 0, stream>>>(pos.data_ptr<T>(), rho.data_ptr<T>(),
                                                                    p.data_ptr<T>(), ptype.data_ptr<int8_t>(),
                                                                    idx.data_ptr<int64_t>(), P, out.data_ptr<T>());
      });
      C10_CUDA_KERNEL_LAUNCH_CHECK();
    });
  });
  return out;
}
#endif  // TORCHSPH_CPU_ONLY

}  // namespace torchsph_fused

TORCHSPH_LIBRARY_IMPL(TORCHSPH_NS, CPU, m) {
  m.impl("wcsph_rates", &torchsph_fused::wcsph_rates_cpu);
  m.impl("adami_wall_pressure", &torchsph_fused::adami_wall_pressure_cpu);
}

#ifndef TORCHSPH_CPU_ONLY
TORCHSPH_LIBRARY_IMPL(TORCHSPH_NS, CUDA, m) {
  m.impl("wcsph_rates", &torchsph_fused::wcsph_rates_cuda);
  m.impl("adami_wall_pressure", &torchsph_fused::adami_wall_pressure_cuda);
}
#endif
