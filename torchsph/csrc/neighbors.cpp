// Schema of the cell-list neighbour op (CPU: neighbors_cpu.cpp, CUDA: neighbors_cuda.cu).
//
//   cell_list(pos, lo, cell_size, box, shape, periodic, morton_bits, num_hashes, rc2, K, S,
//             method="auto") -> (order, idx, count, cell_overflow)
//
// pos (N, dim) float32/float64; lo, cell_size, box (the domain lengths) and shape, periodic
// (0/1) describe the CellGrid (one entry per axis); morton_bits = 0 selects the linear hash
// (x fastest), > 0 the Morton (Z-order) hash of that many bits per axis; num_hashes is the size
// of the hash range; rc2 the squared cutoff; K the neighbour capacity per particle, S the cell
// capacity. method picks an implementation path with the same results: "auto" (the default);
// on the CPU "sort" (at::sort in place of the counting sort) and "mirror" (a serial mirror of the
// CUDA pipeline); on CUDA devices the row write path "direct" or "staged". Results follow the
// NeighborSearch backend contract of torchsph/neighbors.py:
//   order (N,) int64, idx (N, K) int64 into the sorted order (sentinel N), count (N,) int64
//   (true count, may exceed K), cell_overflow () bool (some cell holds more than S).
#include <torch/library.h>

#include "common.h"

TORCHSPH_LIBRARY_FRAGMENT(TORCHSPH_NS, m) {
  m.set_python_module("torchsph.cuda_ext");
  m.def(
      "cell_list(Tensor pos, float[] lo, float[] cell_size, float[] box, int[] shape, "
      "int[] periodic, int morton_bits, int num_hashes, float rc2, int K, int S, str method=\"auto\") -> "
      "(Tensor order, Tensor idx, Tensor count, Tensor cell_overflow)");
}
