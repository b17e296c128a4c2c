// Declarations of the fused interaction ops (implementation in interactions.cu).
//
//   wcsph_rates(pos, vel, rho, p, cs, m, ptype, idx, box, periodic, kernel, h, flags,
//               alpha, beta, eps, delta, c0, rho0, gravity) -> (drho_dt, dv_dt)
//     One pass over each particle's neighbour row computing the sum of the weakly-compressible
//     terms of torchsph.terms selected by ``flags`` (bits: 1 Continuity, 2 PressureGradient,
//     4 ArtificialViscosity, 8 ... with walls, 16 DensityDiffusion, 32 ... with the hydrostatic
//     correction for ``gravity``, 64 kernel-gradient correction of the pressure term), with the
//     same formulas as the pair-sum (scatter-add) path,
//     on fluid rows; wall rows (ptype != 0) get zero rates (walls are fixed).
//   adami_wall_pressure(pos, rho, p, ptype, idx, box, periodic, kernel, h, gravity) -> p_w
//     Adami et al. (2012) eq. 27 for every wall row (ptype != 0); p itself on fluid rows;
//     0 where a wall particle has no fluid neighbour.
//
// pos, vel (N, dim); rho, p, cs, m (N,), all of one floating dtype; ptype (N,) int8; idx (N, K)
// int64 neighbour rows (compact, sentinel N after the last neighbour); box (dim,) domain lengths
// and periodic (dim,) 0/1 for minimum-image displacements; kernel 0 cubic_spline, 1 wendland_c2.
// Built with -DTORCHSPH_CPU_ONLY the namespace is torchsph_cpu (CPU implementation only).
#include <torch/library.h>

#ifdef TORCHSPH_CPU_ONLY
#define TORCHSPH_NS torchsph_cpu
#else
#define TORCHSPH_NS torchsph
#endif
#define TORCHSPH_LIBRARY_FRAGMENT(ns, m) TORCH_LIBRARY_FRAGMENT(ns, m)

TORCHSPH_LIBRARY_FRAGMENT(TORCHSPH_NS, m) {
  m.def(
      "wcsph_rates(Tensor pos, Tensor vel, Tensor rho, Tensor p, Tensor cs, Tensor m, Tensor ptype, "
      "Tensor idx, float[] box, int[] periodic, int kernel, float h, int flags, float alpha, float beta, "
      "float eps, float delta, float c0, float rho0, float[] gravity) -> (Tensor drho_dt, Tensor dv_dt)");
  m.def(
      "adami_wall_pressure(Tensor pos, Tensor rho, Tensor p, Tensor ptype, Tensor idx, float[] box, "
      "int[] periodic, int kernel, float h, float[] gravity) -> Tensor");
}
