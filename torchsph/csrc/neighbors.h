// Cell-list neighbour search, the per-particle code shared by the CUDA kernels
// (neighbors_cuda.cu) and the CPU implementation (neighbors_cpu.cpp): cell coordinates, hash,
// cell boundaries after the sort, one neighbour row. No torch header: tests compile it alone.
//
// Semantics match torchsph.neighbors._torch_backend exactly (same order, same rows):
//   * cell coords floor((x - lo) / size), wrapped (Python modulo) on periodic axes, clamped;
//   * hash linear (x fastest) or Morton (bit b of axis a at b * dim + a);
//   * stencil offsets in itertools.product((-1, 0, 1), repeat=dim) order, out-of-grid cells on
//     non-periodic axes skipped, only the first S particles of each cell scanned, self excluded,
//     minimum image dr - L * rint(dr / L) on periodic axes, r2 < rc2 (rc2 cast to the dtype).
#pragma once

#include "common.h"

namespace torchsph_nbr {

using torchsph_ext::kMaxDim;
using torchsph_ext::t_floor;
using torchsph_ext::t_rint;

// Keys (cell hashes, 0 <= key < num_hashes) are stored in int32 tensors (at::kInt) as 32-bit
// unsigned words while every key fits a non-negative int32, i.e. num_hashes <= 2^31; in int64
// tensors as 64-bit words beyond. The one threshold of both builds.
constexpr bool wide_keys(int64_t num_hashes) { return num_hashes > (int64_t(1) << 31); }
static_assert(!wide_keys(int64_t(1) << 31) && wide_keys((int64_t(1) << 31) + 1), "key width threshold");

template <int D>
struct Stencil { static constexpr int size = D == 1 ? 3 : (D == 2 ? 9 : 27); };

template <typename T>
struct Grid {
  T lo[kMaxDim];
  T size[kMaxDim];
  T box[kMaxDim];
  int64_t shape[kMaxDim];
  int periodic[kMaxDim];
  int morton_bits;  // 0: linear hash
  int any_periodic;
  T rc2;
  int64_t N;
  int64_t K;
  int64_t S;
};

// Positions padded to a power-of-two width so that one particle is one aligned vector load.
template <int D>
struct PadWidth { static constexpr int value = D == 3 ? 4 : D; };

template <typename T, int D>
struct alignas(sizeof(T) * PadWidth<D>::value) PackedPos {
  T x[PadWidth<D>::value];
};

template <typename T, int D>
TSPH_HD PackedPos<T, D> pack(const T* p) {
  PackedPos<T, D> q;
#pragma unroll
  for (int a = 0; a < PadWidth<D>::value; ++a) q.x[a] = a < D ? p[a] : T(0);
  return q;
}

template <typename T>
TSPH_HD int64_t cell_coord(T x, int a, const Grid<T>& g) {
  const T q = t_floor((x - g.lo[a]) / g.size[a]);
  int64_t c = static_cast<int64_t>(q);
  const int64_t n = g.shape[a];
  if (g.periodic[a]) {
    c %= n;
    if (c < 0) c += n;
  }
  c = c < 0 ? 0 : c;
  return c > n - 1 ? n - 1 : c;
}

template <typename T, int D>
TSPH_HD uint64_t cell_hash(const int64_t (&c)[D], const Grid<T>& g) {
  uint64_t h = 0;
  if (g.morton_bits == 0) {
#pragma unroll
    for (int a = D - 1; a >= 0; --a) h = h * static_cast<uint64_t>(g.shape[a]) + static_cast<uint64_t>(c[a]);
  } else {
    for (int b = 0; b < g.morton_bits; ++b) {
#pragma unroll
      for (int a = 0; a < D; ++a) h |= ((static_cast<uint64_t>(c[a]) >> b) & 1ull) << (b * D + a);
    }
  }
  return h;
}

template <typename T, int D>
TSPH_HD void cell_of(const T* p, const Grid<T>& g, int64_t (&c)[D]) {
#pragma unroll
  for (int a = 0; a < D; ++a) c[a] = cell_coord(p[a], a, g);
}

template <typename T, int D>
TSPH_HD uint64_t particle_hash(const T* p, const Grid<T>& g) {
  int64_t c[D];
  cell_of<T, D>(p, g, c);
  return cell_hash<T, D>(c, g);
}

// After the sort: mark where each cell's run of sorted keys starts and ends (no atomics), write
// the int64 order and the packed sorted positions.
template <typename T, int D, typename KeyT, typename ValT>
TSPH_HD void finish_sort_one(int64_t i, const KeyT* skey, const ValT* sval, const T* pos,
                             int64_t N, int32_t* cstart, int32_t* cend, int64_t* order,
                             PackedPos<T, D>* spos) {
  const KeyT k = skey[i];
  if (i == 0 || skey[i - 1] != k) cstart[k] = static_cast<int32_t>(i);
  if (i == N - 1 || skey[i + 1] != k) cend[k] = static_cast<int32_t>(i + 1);
  const int64_t o = static_cast<int64_t>(sval[i]);
  order[i] = o;
  spos[i] = pack<T, D>(pos + o * D);
}

// The o-th cell (0 <= o < 3^D) of the stencil around cell c: false when it lies outside a
// non-periodic domain, else its hash in *h (periodic axes wrap).
template <typename T, int D>
TSPH_HD bool stencil_cell(const int64_t* c, int o, const Grid<T>& g, uint64_t* h) {
  int64_t nc[D];
#pragma unroll
  for (int a = D - 1; a >= 0; --a) {  // axis 0 is the slowest digit, as in itertools.product
    const int off = o % 3 - 1;
    o /= 3;
    int64_t v = c[a] + off;
    const int64_t n = g.shape[a];
    if (g.periodic[a]) {
      v = v < 0 ? v + n : (v >= n ? v - n : v);
    } else if (v < 0 || v >= n) {
      return false;
    }
    nc[a] = v;
  }
  *h = cell_hash<T, D>(nc, g);
  return true;
}

// Squared distance of two packed positions (minimum image on the periodic axes when ``periodic``).
template <typename T, int D>
TSPH_HD T distance2(const PackedPos<T, D>& p, const PackedPos<T, D>& q, const Grid<T>& g, bool periodic) {
  T r2 = T(0);
#pragma unroll
  for (int a = 0; a < D; ++a) {
    T dr = p.x[a] - q.x[a];
    if (periodic && g.periodic[a]) dr = dr - g.box[a] * t_rint(dr / g.box[a]);
    r2 = a == 0 ? dr * dr : r2 + dr * dr;
  }
  return r2;
}

// One row of the neighbour list: particle i (sorted numbering) against the first S particles
// of each of its 3^D neighbour cells.
// The row goes to ``row`` (K entries of IdxT: the output row itself, or a shared-memory staging
// row that the block copies out coalesced); the true count to count[i].
template <typename T, int D, typename IdxT>
TSPH_HD void neighbor_row(int64_t i, const PackedPos<T, D>* __restrict__ spos,
                          const int32_t* __restrict__ cstart, const int32_t* __restrict__ cend,
                          const Grid<T>& g, IdxT* __restrict__ row, int64_t* __restrict__ count,
                          bool* cell_overflow) {
  const PackedPos<T, D> p = spos[i];
  int64_t c[D];
  cell_of<T, D>(p.x, g, c);
  {
    const uint64_t h = cell_hash<T, D>(c, g);
    if (cend[h] - cstart[h] > g.S) *cell_overflow = true;  // benign race: every writer stores true
  }
  const int64_t K = g.K;
  int64_t cnt = 0;
  for (int o = 0; o < Stencil<D>::size; ++o) {
    uint64_t h;
    if (!stencil_cell<T, D>(c, o, g, &h)) continue;
    const int64_t s = cstart[h];
    int64_t e = cend[h];
    if (e - s > g.S) e = s + g.S;
    for (int64_t j = s; j < e; ++j) {
      if (j == i) continue;
      const PackedPos<T, D> q = spos[j];  // one vector load
      if (distance2<T, D>(p, q, g, g.any_periodic != 0) < g.rc2) {
        if (cnt < K) row[cnt] = static_cast<IdxT>(j);
        ++cnt;
      }
    }
  }
  for (int64_t k = cnt; k < K; ++k) row[k] = static_cast<IdxT>(g.N);
  count[i] = cnt;
}

}  // namespace torchsph_nbr
