// Fused interactions, the per-particle code shared by the CUDA kernels (interactions_cuda.cu)
// and the CPU implementation (interactions_cpu.cpp): every weakly-compressible pair term of one
// particle in one pass over its neighbour row (gather formulation: each particle sums its own
// row, so no atomics are needed and the result is deterministic). No torch header.
//
// Formulas (torchsph/terms.py and torchsph/walls.py; i the row, j a neighbour, r_ij = x_i - x_j
// (minimum image on periodic axes), v_ij = v_i - v_j, F_ij = (1/r) dW/dr, grad_i W_ij = F_ij r_ij):
//   Continuity          drho_i +=  m_j F v_ij.r_ij; KGC_CONT: m_j F (L_i^T v_ij).r_ij = sum_ab L_ab J_ab,
//                       J_ab = sum_j m_j F v_ij[a] r_ij[b] (L_i as for the pressure term)
//   PressureGradient    dv_i   += -m_j (p_i/rho_i^2 + p_j/rho_j^2) F r_ij
//   ArtificialViscosity dv_i   += -m_j Pi_ij F r_ij, Pi_ij = (-alpha c_ij mu + beta mu^2)/rho_ij,
//                       mu = min(h v_ij.r_ij/(r^2 + eps h^2), 0); fluid j only unless AV_WALLS
//   DensityDiffusion    drho_i += 2 delta h c0 (rho_j - rho_i + rho0 g.r_ij/c0^2) (-F r^2)/(r^2 + 0.01 h^2)
//                                  m_j/rho_j, fluid i and j only; DD_LOCAL: (rho_i + rho_j) g.r_ij /
//                                  (c_i^2 + c_j^2) in place of rho0 g.r_ij/c0^2
//   InternalEnergy      de_i   += 1/2 m_j (p_i/rho_i^2 + p_j/rho_j^2 [ENERGY] + Pi_ij [ENERGY_AV]) F v_ij.r_ij
//                       (Pi_ij as in ArtificialViscosity, on the same pairs)
//   TensileCorrection   dv_i   += -m_j (R_i + R_j) f^n F r_ij, R = epsilon max(-p, 0)/rho^2, f = W/W(dp);
//                       TENSILE_ENERGY: de_i += 1/2 m_j (R_i + R_j) f^n F v_ij.r_ij
//   Adami walls         p_w = sum_f W (p_f + rho_f g.r_wf) / sum_f W over fluid neighbours f
//   spray (torchsph.spray.AmbientSpray, SPRAY_TERMS):
//     SPRAY_AV          dv_i   += -m_j Pi^s_ij F r_ij, Pi^s_ij = -alpha_spray c^s_ij mu / rho_ij,
//                       c^s_ij = (cs_spray_i + cs_spray_j) / 2 (mu as above), fluid j only
//     MOMENT            moment_i = sum_j (m_j/rho_j) (-F) r^2 / D over all j (the support moment)
// Kernels exactly as torchsph/kernels.py (support 2h, tails within TAIL of the edge zeroed).
#pragma once

#include "common.h"

namespace torchsph_fused {

using torchsph_ext::kMaxDim;
using torchsph_ext::t_rint;
using torchsph_ext::t_sqrt;

constexpr double kTail = 1e-6;  // torchsph.kernels.TAIL
constexpr int CONTINUITY = 1, PRESSURE = 2, AV = 4, AV_WALLS = 8, DD = 16, DD_HYDRO = 32, KGC = 64,
              DD_LOCAL = 128, ENERGY = 256, ENERGY_AV = 512, TENSILE = 1024, TENSILE_ENERGY = 2048,
              KGC_CONT = 4096, KGC_EIG = 8192, SPRAY_AV = 16384, MOMENT = 32768;
// The internal-energy and artificial-stress terms; the row code has them (TH) only in the
// instantiations that need them (see Variant), so that a scene without them runs the code it ran
// before.
constexpr int THERMO_TERMS = ENERGY | ENERGY_AV | TENSILE | TENSILE_ENERGY;
constexpr int ENERGY_OUT = ENERGY | ENERGY_AV | TENSILE_ENERGY;  // flags that make de_dt
// The spray model's extra viscosity and support moment; like THERMO_TERMS, only in the
// instantiations that need them (SP).
constexpr int SPRAY_TERMS = SPRAY_AV | MOMENT;
constexpr int ALL_FLAGS = 2 * MOMENT - 1;

// The compiled variants of the row code: <KG, TH, KC, SP> = moment matrix and corrected pressure
// (KGC), energy and artificial stress (THERMO_TERMS), corrected continuity (KGC_CONT), the spray
// terms (SPRAY_TERMS). Seven are built: none, KG, TH, and all of KG, TH, KC (which covers every
// other combination: inside it each term also checks its flag); with SP: SP alone, KG and SP, and
// all four. A scene without the spray terms runs the code it ran before they existed.
enum class Variant { kPlain, kKG, kTH, kAll, kPlainSP, kKGSP, kAllSP };
constexpr Variant variant_of(int flags) {
  const bool kg = flags & KGC, th = flags & THERMO_TERMS, kc = flags & KGC_CONT, sp = flags & SPRAY_TERMS;
  if (sp) return !kg && !th && !kc ? Variant::kPlainSP : kg && !th && !kc ? Variant::kKGSP : Variant::kAllSP;
  return !kg && !th && !kc ? Variant::kPlain : kg && !th && !kc ? Variant::kKG
                                            : !kg && th && !kc ? Variant::kTH : Variant::kAll;
}
// The guards of the kernel-gradient correction (torchsph.terms.CORRECTION_GUARDS): L_i = M_i^-1
// where the guard holds, else L_i = I. "trace" (no flag): tr(M)/D >= kMinMoment and det(M) > 0;
// "eigenvalue" (flag KGC_EIG): the smallest eigenvalue of M >= kMinEigenvalue, tested as
// M - kMinEigenvalue I positive definite (its leading principal minors > 0, Sylvester).
constexpr double kMinMoment = 0.9;      // torchsph.terms.MIN_MOMENT
constexpr double kMinEigenvalue = 0.25;  // torchsph.terms.MIN_EIGENVALUE
constexpr int FLUID = 0;

// Threads per neighbour row of the CUDA kernels (a divisor of the warp up to 16); the CPU walks
// each row whole, in order, whatever the value.
constexpr bool valid_threads_per_row(int64_t tpr) {
  return tpr == 1 || tpr == 2 || tpr == 4 || tpr == 8 || tpr == 16;
}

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
  T tc_epsilon, tc_inv_w_dp;  // TensileCorrection epsilon, 1 / W(dp)
  int tc_n;                   // TensileCorrection exponent n
  T alpha_spray;              // SPRAY_AV: the Monaghan alpha of the spray pairs
  int64_t N, K;
};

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

// Whether the guard of ``flags`` lets the correction act on the symmetric moment matrix M (lower
// triangle filled): "eigenvalue" (KGC_EIG) M - kMinEigenvalue I positive definite, else "trace"
// tr(M)/D >= kMinMoment (det(M) > 0 is checked where the inverse is formed).
template <typename T, int D>
TSPH_HD bool kgc_guard(const T (&M)[D][D], int flags) {
  if (flags & KGC_EIG) {
    const T c = T(kMinEigenvalue);
    const T xx = M[0][0] - c;
    if (!(xx > T(0))) return false;
    if constexpr (D == 1) {
      return true;
    } else {
      const T yx = M[1][0], yy = M[1][1] - c;
      const T m2 = xx * yy - yx * yx;
      if (!(m2 > T(0))) return false;
      if constexpr (D == 2) {
        return true;
      } else {
        const T zx = M[2][0], zy = M[2][1], zz = M[2][2] - c;
        const T m3 = xx * (yy * zz - zy * zy) - yx * (yx * zz - zy * zx) + zx * (yx * zy - yy * zx);
        return m3 > T(0);
      }
    }
  }
  T tr = 0;
#pragma unroll
  for (int k = 0; k < D; ++k) tr += M[k][k];
  return tr >= T(kMinMoment) * T(D);
}

// L = M^-1 applied to a (in place) for the symmetric D x D moment matrix M (lower triangle
// filled), when kgc_guard holds and det(M) > 0; a is left as it is otherwise (L = I).
template <typename T, int D>
TSPH_HD void apply_kgc(const T (&M)[D][D], T* a, int flags) {
  if (!kgc_guard<T, D>(M, flags)) return;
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

// sum_ab L_ab J_ab with L = M^-1 (M symmetric, lower triangle filled) under the conditions of
// apply_kgc, else (L = I) the trace of J: the kernel-corrected continuity sum.
template <typename T, int D>
TSPH_HD T kgc_contract(const T (&M)[D][D], const T (&J)[D][D], int flags) {
  T trJ = 0;
#pragma unroll
  for (int k = 0; k < D; ++k) trJ += J[k][k];
  if (!kgc_guard<T, D>(M, flags)) return trJ;
  if constexpr (D == 1) {
    return M[0][0] > T(0) ? J[0][0] / M[0][0] : trJ;
  } else if constexpr (D == 2) {
    const T xx = M[0][0], xy = M[1][0], yy = M[1][1];
    const T det = xx * yy - xy * xy;
    if (!(det > T(0))) return trJ;
    return (yy * J[0][0] - xy * (J[0][1] + J[1][0]) + xx * J[1][1]) / det;
  } else {
    const T xx = M[0][0], yx = M[1][0], yy = M[1][1], zx = M[2][0], zy = M[2][1], zz = M[2][2];
    const T c00 = yy * zz - zy * zy, c01 = zy * zx - yx * zz, c02 = yx * zy - yy * zx;
    const T c11 = xx * zz - zx * zx, c12 = yx * zx - xx * zy, c22 = xx * yy - yx * yx;
    const T det = xx * c00 + yx * c01 + zx * c02;
    if (!(det > T(0))) return trJ;
    return (c00 * J[0][0] + c11 * J[1][1] + c22 * J[2][2] + c01 * (J[0][1] + J[1][0]) + c02 * (J[0][2] + J[2][0]) +
            c12 * (J[1][2] + J[2][1])) /
           det;
  }
}

// Partial sums of one neighbour row (or of a strided part of it: entries first, first + stride, ...).
template <typename T, int D>
struct RowSums {
  T cont, diff, de, mom, acc[D], acc_p[D], M[D][D], J[D][D];
  TSPH_HD void zero() {
    cont = diff = de = mom = T(0);
#pragma unroll
    for (int a = 0; a < D; ++a) {
      acc[a] = acc_p[a] = T(0);
#pragma unroll
      for (int b = 0; b < D; ++b) M[a][b] = J[a][b] = T(0);
    }
  }
};

// Rates of particle i, in the variant <KG, TH, KC, SP> (see Variant). KG: the moment matrix and the
// kernel-gradient-corrected pressure term (flag KGC; Bonet & Lok 1999); TH: the internal-energy and
// artificial-stress terms (THERMO_TERMS); KC: the corrected continuity (KGC_CONT); SP: the spray
// terms (SPRAY_TERMS, each checking its flag; cs_spray is read only under SPRAY_AV). With KC (the
// kAll variants) every corrected term checks its flag; without it, KG means KGC is set.
// wcsph_row_part adds the row entries first, first + stride, ... to S (stride 1: the whole row,
// what the CPU build and the one-thread-per-row kernel do); wcsph_row_finish turns complete sums
// into the rates.
template <typename T, int D, int KT, bool KG, bool TH, bool KC, bool SP>
TSPH_HD void wcsph_row_part(int64_t i, int64_t first, int64_t stride, const T* __restrict__ pos,
                            const T* __restrict__ vel, const T* __restrict__ rho, const T* __restrict__ p,
                            const T* __restrict__ cs, const T* __restrict__ m, const int8_t* __restrict__ ptype,
                            const int64_t* __restrict__ idx, const T* __restrict__ cs_spray, const Params<T>& P,
                            RowSums<T, D>& S) {
  const int flags = P.flags;
  const T rho_i = rho[i], p_i = p[i], cs_i = cs[i];
  const T css_i = SP && (flags & SPRAY_AV) ? cs_spray[i] : T(0);  // SP: c_i if i is spray, else 0
  const T pi_i = p_i / (rho_i * rho_i);
  // artificial-stress coefficient R_i (Pa m^6/kg^2), TH only
  const T R_i = TH && (flags & TENSILE) ? P.tc_epsilon * (p_i < T(0) ? -p_i : T(0)) / (rho_i * rho_i) : T(0);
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
    if (flags & CONTINUITY) {
      if (KC && (flags & KGC_CONT)) {
        const T mF = m_j * F;
#pragma unroll
        for (int a = 0; a < D; ++a) {
          const T mv = mF * (v_i[a] - vel[j * D + a]);
#pragma unroll
          for (int b = 0; b < D; ++b) S.J[a][b] += mv * d[b];
        }
      } else {
        S.cont += m_j * F * vr;
      }
    }
    if (KC) {  // the moment matrix, whatever the pressure term does
      const T wv = -(m_j / rho_j) * F;
#pragma unroll
      for (int a = 0; a < D; ++a)
#pragma unroll
        for (int b = 0; b <= a; ++b) S.M[a][b] += wv * d[a] * d[b];
    }
    T coef = 0;  // pair coefficient of -F r_ij in dv_i
    if (flags & PRESSURE) {
      const T cp = m_j * (pi_i + p[j] / (rho_j * rho_j)) * F;
      if (KG && (!KC || (flags & KGC))) {
#pragma unroll
        for (int a = 0; a < D; ++a) S.acc_p[a] -= cp * d[a];
        if (!KC) {
          const T wv = -(m_j / rho_j) * F;
#pragma unroll
          for (int a = 0; a < D; ++a)
#pragma unroll
            for (int b = 0; b <= a; ++b) S.M[a][b] += wv * d[a] * d[b];
        }
      } else {
        coef += cp;
      }
    }
    T ecoef = 0;  // TH: pair coefficient of 1/2 m_j F v_ij.r_ij in de_i
    if (TH && (flags & ENERGY)) ecoef += pi_i + p[j] / (rho_j * rho_j);
    const int av_flags = TH ? (AV | ENERGY_AV) : AV;
    if ((flags & av_flags) && (fluid_j || (flags & AV_WALLS))) {
      T mu = P.h * vr / (r2 + P.eps_h2);
      mu = mu < T(0) ? mu : T(0);
      const T c_ij = T(0.5) * (cs_i + cs[j]);
      const T rho_ij = T(0.5) * (rho_i + rho_j);
      const T pi_ij = (-P.alpha * c_ij * mu + P.beta * mu * mu) / rho_ij;
      if (!TH || (flags & AV)) coef += m_j * pi_ij * F;
      if (TH && (flags & ENERGY_AV)) ecoef += pi_ij;
    }
    if (SP && (flags & SPRAY_AV) && fluid_j) {  // the extra viscosity of the pairs with a spray particle
      const T c_s = T(0.5) * (css_i + cs_spray[j]);
      if (c_s > T(0)) {
        T mu = P.h * vr / (r2 + P.eps_h2);
        mu = mu < T(0) ? mu : T(0);
        const T rho_ij = T(0.5) * (rho_i + rho_j);
        const T pi_s = (-P.alpha_spray * c_s * mu) / rho_ij;
        coef += m_j * pi_s * F;
      }
    }
    if (SP && (flags & MOMENT)) S.mom += -(m_j / rho_j) * F * r2;
    if (TH && (flags & TENSILE)) {
      const T R_j = P.tc_epsilon * (p[j] < T(0) ? -p[j] : T(0)) / (rho_j * rho_j);
      const T q = w * P.tc_inv_w_dp;
      T fn = T(1);
      for (int e = 0; e < P.tc_n; ++e) fn *= q;
      const T rf = (R_i + R_j) * fn;
      coef += m_j * rf * F;
      if (flags & TENSILE_ENERGY) ecoef += rf;
    }
    if (TH) S.de += m_j * ecoef * F * vr;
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

template <typename T, int D, bool KG, bool TH, bool KC, bool SP>
TSPH_HD void wcsph_row_finish(int64_t i, RowSums<T, D>& S, const Params<T>& P, T* __restrict__ drho_out,
                              T* __restrict__ dv_out, T* __restrict__ de_out, T* __restrict__ mom_out) {
  if (KC && (P.flags & KGC_CONT)) S.cont += kgc_contract<T, D>(S.M, S.J, P.flags);
  drho_out[i] = S.cont + P.dd_coef * S.diff;
  if (TH && (P.flags & ENERGY_OUT)) de_out[i] = T(0.5) * S.de;
  if (SP && (P.flags & MOMENT)) mom_out[i] = S.mom / T(D);
  if (KG && (!KC || (P.flags & KGC))) apply_kgc<T, D>(S.M, S.acc_p, P.flags);
#pragma unroll
  for (int a = 0; a < D; ++a) dv_out[i * D + a] = S.acc[a] + S.acc_p[a];
}

template <typename T, int D, bool TH, bool SP>
TSPH_HD void wall_rates(int64_t i, const Params<T>& P, T* __restrict__ drho_out, T* __restrict__ dv_out,
                        T* __restrict__ de_out, T* __restrict__ mom_out) {
  // walls do not move: their rates are never used (Solver.advance masks them); no wall is spray
  drho_out[i] = T(0);
  if (TH && (P.flags & ENERGY_OUT)) de_out[i] = T(0);
  if (SP && (P.flags & MOMENT)) mom_out[i] = T(0);
#pragma unroll
  for (int a = 0; a < D; ++a) dv_out[i * D + a] = T(0);
}

template <typename T, int D, int KT, bool KG, bool TH, bool KC, bool SP>
TSPH_HD void wcsph_row(int64_t i, const T* __restrict__ pos, const T* __restrict__ vel, const T* __restrict__ rho,
                       const T* __restrict__ p, const T* __restrict__ cs, const T* __restrict__ m,
                       const int8_t* __restrict__ ptype, const int64_t* __restrict__ idx,
                       const T* __restrict__ cs_spray, const Params<T>& P, T* __restrict__ drho_out,
                       T* __restrict__ dv_out, T* __restrict__ de_out, T* __restrict__ mom_out) {
  if (ptype[i] != FLUID) {
    wall_rates<T, D, TH, SP>(i, P, drho_out, dv_out, de_out, mom_out);
    return;
  }
  RowSums<T, D> S;
  S.zero();
  wcsph_row_part<T, D, KT, KG, TH, KC, SP>(i, 0, 1, pos, vel, rho, p, cs, m, ptype, idx, cs_spray, P, S);
  wcsph_row_finish<T, D, KG, TH, KC, SP>(i, S, P, drho_out, dv_out, de_out, mom_out);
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

// Normalisation sigma of kernel kt (0 cubic spline, 1 Wendland C2) in dimension dim: W = sigma / h^dim w(q).
inline double kernel_sigma(int kt, int64_t dim) {
  const double pi = 3.14159265358979323846;
  if (kt == 0) return dim == 1 ? 2.0 / 3.0 : dim == 2 ? 10.0 / (7.0 * pi) : 1.0 / pi;
  return dim == 1 ? 5.0 / 8.0 : dim == 2 ? 7.0 / (4.0 * pi) : 21.0 / (16.0 * pi);
}

}  // namespace torchsph_fused
