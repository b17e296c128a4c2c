// Schema of the fused interaction ops (CPU: interactions_cpu.cpp, CUDA: interactions_cuda.cu).
//
//   wcsph_rates(pos, vel, rho, p, cs, m, ptype, idx, box, periodic, kernel, h, flags,
//               alpha, beta, eps, delta, c0, rho0, gravity, tc_epsilon=0, tc_n=4, tc_w_dp=1,
//               threads_per_row=1, cs_spray=None, alpha_spray=0) -> (drho_dt, dv_dt, de_dt, moment)
//     One pass over each particle's neighbour row computing the sum of the weakly-compressible
//     terms of torchsph.terms selected by ``flags`` (bits: 1 Continuity, 2 PressureGradient,
//     4 ArtificialViscosity, 8 ... with walls, 16 DensityDiffusion, 32 ... with the hydrostatic
//     correction for ``gravity``, 64 kernel-gradient correction of the pressure term, 128 the
//     local hydrostatic correction, 256 InternalEnergy's pressure work, 512 its AV heating (the
//     Pi_ij of alpha, beta on the pairs of bit 8), 1024 TensileCorrection in dv_dt (epsilon
//     tc_epsilon, exponent tc_n, W(dp) = tc_w_dp), 2048 its work in de_dt, 4096 kernel-gradient
//     correction of the continuity term, 8192 the "eigenvalue" guard of both corrections in place
//     of the "trace" guard, 16384 the spray model's extra Monaghan viscosity on the fluid pairs,
//     alpha_spray with c_ij the mean of cs_spray (N,) (torchsph.spray.AmbientSpray), 32768 the
//     support moment sum_j (m_j/rho_j) (-F_ij) r_ij^2 / dim over all neighbours in ``moment``),
//     with the same formulas as the pair-sum (scatter-add)
//     path, on fluid rows; wall rows (ptype != 0) get zero rates (walls are fixed) and a zero
//     moment. de_dt is (N,) when a bit of 256, 512, 2048 is set, moment (N,) when 32768 is,
//     else each is empty (0,); cs_spray is read only under 16384.
//   adami_wall_pressure(pos, rho, p, ptype, idx, box, periodic, kernel, h, gravity,
//                       threads_per_row=1) -> p_w
//     Adami et al. (2012) eq. 27 for every wall row (ptype != 0); p itself on fluid rows;
//     0 where a wall particle has no fluid neighbour.
//
// pos, vel (N, dim); rho, p, cs, m (N,), all of one floating dtype; ptype (N,) int8; idx (N, K)
// int64 neighbour rows (compact, sentinel N after the last neighbour); box (dim,) domain lengths
// and periodic (dim,) 0/1 for minimum-image displacements; kernel 0 cubic_spline, 1 wendland_c2.
// threads_per_row (1, 2, 4, 8, 16): threads of a CUDA kernel that share one row (the CPU walks
// each row whole); the sums are the same up to the order of the additions.
#include <torch/library.h>

#include "common.h"

TORCHSPH_LIBRARY_FRAGMENT(TORCHSPH_NS, m) {
  m.def(
      "wcsph_rates(Tensor pos, Tensor vel, Tensor rho, Tensor p, Tensor cs, Tensor m, Tensor ptype, "
      "Tensor idx, float[] box, int[] periodic, int kernel, float h, int flags, float alpha, float beta, "
      "float eps, float delta, float c0, float rho0, float[] gravity, float tc_epsilon=0., int tc_n=4, "
      "float tc_w_dp=1., int threads_per_row=1, Tensor? cs_spray=None, float alpha_spray=0.) -> "
      "(Tensor drho_dt, Tensor dv_dt, Tensor de_dt, Tensor moment)");
  m.def(
      "adami_wall_pressure(Tensor pos, Tensor rho, Tensor p, Tensor ptype, Tensor idx, float[] box, "
      "int[] periodic, int kernel, float h, float[] gravity, int threads_per_row=1) -> Tensor");
}
