// Declaration of the cell-list neighbour op (kernels in neighbors_cuda.cu).
//
//   torchsph::cell_list(pos, lo, cell_size, box, shape, periodic, morton_bits, num_hashes,
//                       rc2, K, S) -> (order, idx, count, cell_overflow)
//
// pos (N, dim) float32/float64; lo, cell_size, box (the domain lengths) and shape, periodic
// (0/1) describe the CellGrid (one entry per axis); morton_bits = 0 selects the linear hash
// (x fastest), > 0 the Morton (Z-order) hash of that many bits per axis; num_hashes is the size
// of the hash range; rc2 the squared cutoff; K the neighbour capacity per particle, S the cell
// capacity. Results follow the NeighborSearch backend contract of torchsph/neighbors.py:
//   order (N,) int64, idx (N, K) int64 into the sorted order (sentinel N), count (N,) int64
//   (true count, may exceed K), cell_overflow () bool (some cell holds more than S).
// Built with -DTORCHSPH_CPU_ONLY (kernel-logic tests without a GPU) the namespace is
// torchsph_cpu, so both builds can never clash in one process.
#include <torch/library.h>

#ifdef TORCHSPH_CPU_ONLY
#define TORCHSPH_NS torchsph_cpu
#else
#define TORCHSPH_NS torchsph
#endif
#define TORCHSPH_LIBRARY_FRAGMENT(ns, m) TORCH_LIBRARY_FRAGMENT(ns, m)

TORCHSPH_LIBRARY_FRAGMENT(TORCHSPH_NS, m) {
  m.set_python_module("torchsph.cuda_ext");
  m.def(
      "cell_list(Tensor pos, float[] lo, float[] cell_size, float[] box, int[] shape, "
      "int[] periodic, int morton_bits, int num_hashes, float rc2, int K, int S) -> "
      "(Tensor order, Tensor idx, Tensor count, Tensor cell_overflow)");
}
