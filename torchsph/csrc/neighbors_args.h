// Host side of the cell_list op shared by both devices (neighbors_cpu.cpp, neighbors_cuda.cu):
// argument checks, the Grid from the op arguments, the outputs, and the dispatch over dtype and
// dimension.
#pragma once

#include <ATen/ATen.h>
#include <ATen/Dispatch.h>

#include <limits>
#include <tuple>

#include "neighbors.h"

namespace torchsph_nbr {

using Result = std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor>;

template <typename T>
Grid<T> make_grid(int64_t dim, at::ArrayRef<double> lo, at::ArrayRef<double> cell_size,
                  at::ArrayRef<double> box, at::IntArrayRef shape, at::IntArrayRef periodic,
                  int64_t morton_bits, double rc2, int64_t N, int64_t K, int64_t S) {
  Grid<T> g{};
  g.any_periodic = 0;
  for (int a = 0; a < kMaxDim; ++a) {
    const bool on = a < dim;
    g.lo[a] = on ? static_cast<T>(lo[a]) : T(0);
    g.size[a] = on ? static_cast<T>(cell_size[a]) : T(1);
    g.box[a] = on ? static_cast<T>(box[a]) : T(1);
    g.shape[a] = on ? shape[a] : 1;
    g.periodic[a] = on ? static_cast<int>(periodic[a] != 0) : 0;
    g.any_periodic |= g.periodic[a];
  }
  g.morton_bits = static_cast<int>(morton_bits);
  g.rc2 = static_cast<T>(rc2);
  g.N = N;
  g.K = K;
  g.S = S;
  return g;
}

inline void check_args(const at::Tensor& pos, at::ArrayRef<double> lo, at::ArrayRef<double> cell_size,
                       at::ArrayRef<double> box, at::IntArrayRef shape, at::IntArrayRef periodic,
                       int64_t morton_bits, int64_t num_hashes, int64_t K, int64_t S) {
  TORCH_CHECK(pos.dim() == 2, "cell_list: positions must be (N, dim), got ", pos.sizes());
  const int64_t dim = pos.size(1);
  TORCH_CHECK(dim >= 1 && dim <= kMaxDim, "cell_list: dim must be 1, 2 or 3, got ", dim);
  TORCH_CHECK(pos.scalar_type() == at::kFloat || pos.scalar_type() == at::kDouble,
              "cell_list: positions must be float32 or float64, got ", pos.scalar_type());
  TORCH_CHECK(static_cast<int64_t>(lo.size()) == dim && static_cast<int64_t>(cell_size.size()) == dim &&
                  static_cast<int64_t>(box.size()) == dim && static_cast<int64_t>(shape.size()) == dim &&
                  static_cast<int64_t>(periodic.size()) == dim,
              "cell_list: lo, cell_size, box, shape and periodic need one entry per axis");
  TORCH_CHECK(pos.size(0) < std::numeric_limits<int32_t>::max(), "cell_list: at most 2^31 - 2 particles");
  TORCH_CHECK(K >= 0 && S >= 1, "cell_list: need K >= 0 and S >= 1, got K=", K, " S=", S);
  TORCH_CHECK(morton_bits >= 0 && morton_bits * dim <= 63, "cell_list: bad morton_bits ", morton_bits);
  int64_t cells = 1;
  for (int64_t a = 0; a < dim; ++a) {
    TORCH_CHECK(shape[a] >= 1, "cell_list: grid shape must be positive");
    if (morton_bits > 0) TORCH_CHECK(shape[a] <= (int64_t(1) << morton_bits), "cell_list: shape exceeds morton_bits");
    cells *= shape[a];
  }
  TORCH_CHECK(num_hashes >= (morton_bits > 0 ? (int64_t(1) << (morton_bits * dim)) : cells),
              "cell_list: num_hashes smaller than the hash range");
}

// Inputs and outputs of one cell_list call, as the device implementations take them.
struct Call {
  at::Tensor pos;  // (N, dim), contiguous
  int64_t num_hashes;
  at::Tensor order, idx, count, over;  // the outputs
};

// The op for either device: checks, the empty case, contiguous positions and the four outputs,
// which run(dim_tag, grid, call) fills for the dtype and dimension of pos (dim_tag:
// std::integral_constant<int, D>, grid: Grid<T>).
template <typename Run>
Result cell_list_common(const at::Tensor& pos_in, at::ArrayRef<double> lo, at::ArrayRef<double> cell_size,
                        at::ArrayRef<double> box, at::IntArrayRef shape, at::IntArrayRef periodic,
                        int64_t morton_bits, int64_t num_hashes, double rc2, int64_t K, int64_t S, Run&& run) {
  check_args(pos_in, lo, cell_size, box, shape, periodic, morton_bits, num_hashes, K, S);
  const int64_t N = pos_in.size(0), dim = pos_in.size(1);
  auto li = pos_in.options().dtype(at::kLong);
  at::Tensor over = at::zeros({}, pos_in.options().dtype(at::kBool));
  if (N == 0) return {at::empty({0}, li), at::empty({0, K}, li), at::empty({0}, li), over};
  Call call{pos_in.contiguous(), num_hashes, at::empty({N}, li), at::empty({N, K}, li), at::empty({N}, li), over};
  AT_DISPATCH_FLOATING_TYPES(call.pos.scalar_type(), "cell_list", [&] {
    const Grid<scalar_t> g =
        make_grid<scalar_t>(dim, lo, cell_size, box, shape, periodic, morton_bits, rc2, N, K, S);
    torchsph_ext::dispatch_dim(dim, [&](auto dim_tag) { run(dim_tag, g, call); });
  });
  return {call.order, call.idx, call.count, call.over};
}

}  // namespace torchsph_nbr
