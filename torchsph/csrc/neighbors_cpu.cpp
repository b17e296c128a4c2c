// cell_list on the CPU: the same results as the CUDA kernels and the torch backend, with
// CPU-friendly passes (method "auto"):
//   1. hash every particle (parallel over chunks of particles) into 32- or 64-bit keys;
//   2. counting sort by key (histogram, exclusive scan, scatter in input order): O(N + cells),
//      stable, so the permutation equals at::sort(stable=true); the scatter also writes the
//      int64 order and the packed sorted positions (no separate reorder pass);
//   3. cell start of key k is off[k], its end off[k + 1] (empty cells: start == end);
//   4. rows (parallel over chunks of particles, handed out dynamically): the 3^D stencil ranges
//      are computed once per run of particles of one cell, candidates are tested branch-free, in
//      the kernels' order (stencil order, then ascending j), so every row equals neighbor_row's.
// A hash range much larger than N (sparse Morton codes) would make the counting sort's O(cells)
// passes dominate; step 2 is then at::sort(stable) of the keys.
// Methods for tests: "sort" takes the at::sort step always; "mirror" runs a serial mirror of
// the CUDA pipeline over the shared finish_sort_one and neighbor_row (neighbors.h).
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <atomic>
#include <cstring>
#include <string>

#include "neighbors_args.h"

namespace torchsph_nbr {

template <typename T, int D, bool Periodic>
void cpu_rows(int64_t b, int64_t e, const PackedPos<T, D>* __restrict__ spos, const int32_t* __restrict__ off,
              const Grid<T>& g, int64_t* __restrict__ idx, int64_t* __restrict__ count, bool* cell_overflow) {
  const int64_t K = g.K, N = g.N;
  int64_t rs[Stencil<D>::size], re[Stencil<D>::size];
  int nr = 0;
  int64_t run_end = b;  // particles [.., run_end) share the stencil in rs/re
  bool over = false;
  int64_t dummy = 0;
  for (int64_t i = b; i < e; ++i) {
    const PackedPos<T, D> p = spos[i];
    if (i >= run_end) {  // first particle of a cell (or of this chunk): its stencil ranges
      int64_t c[D];
      cell_of<T, D>(p.x, g, c);
      const uint64_t h0 = cell_hash<T, D>(c, g);
      if (off[h0 + 1] - off[h0] > g.S) over = true;
      run_end = off[h0 + 1];
      nr = 0;
      for (int o = 0; o < Stencil<D>::size; ++o) {
        uint64_t h;
        if (!stencil_cell<T, D>(c, o, g, &h)) continue;
        const int64_t s = off[h];
        int64_t t = off[h + 1];
        if (t - s > g.S) t = s + g.S;
        if (t > s) {
          if (nr > 0 && re[nr - 1] == s) {  // continues the previous range (next cell along the
            re[nr - 1] = t;                 // last axis): one loop, same j order
          } else {
            rs[nr] = s;
            re[nr] = t;
            ++nr;
          }
        }
      }
    }
    int64_t* __restrict__ row = idx + i * K;
    int64_t cnt = 0;
    for (int r = 0; r < nr; ++r) {
      const int64_t s = rs[r], t = re[r];
      for (int64_t j = s; j < t; ++j) {
        const bool ok = (distance2<T, D>(p, spos[j], g, Periodic) < g.rc2) & (j != i);
        int64_t* dst = cnt < K ? row + cnt : &dummy;  // branch-free append; the count goes on past K
        *dst = j;
        cnt += ok;
      }
    }
    for (int64_t k = cnt; k < K; ++k) row[k] = N;
    count[i] = cnt;
  }
  if (over) *cell_overflow = true;
}

// f(b, e) over [0, N) in chunks handed out by an atomic counter to at::get_num_threads()
// workers: a worker that the OS deschedules (other processes on the cores) holds up at most one
// chunk, where the static halves of at::parallel_for would hold up half of the work.
template <typename F>
void parallel_chunks(int64_t N, int64_t chunk, const F& f) {
  const int64_t nchunks = (N + chunk - 1) / chunk;
  const int64_t workers = std::min<int64_t>(at::get_num_threads(), nchunks);
  if (workers <= 1 || at::in_parallel_region()) {
    f(int64_t(0), N);
    return;
  }
  std::atomic<int64_t> next{0};
  at::parallel_for(0, workers, 1, [&](int64_t, int64_t) {
    for (int64_t c = next.fetch_add(1); c < nchunks; c = next.fetch_add(1))
      f(c * chunk, std::min(N, (c + 1) * chunk));
  });
}

template <typename KeyT, typename T, int D>
void run_cpu(std::integral_constant<int, D>, const Grid<T>& g, Call& call, bool force_sort) {
  const int64_t N = g.N, num_hashes = call.num_hashes;
  const T* p = call.pos.data_ptr<T>();
  auto opt = call.pos.options();
  const auto key_dtype = sizeof(KeyT) == 4 ? at::kInt : at::kLong;
  at::Tensor keys = at::empty({N}, opt.dtype(key_dtype));
  auto* kp = reinterpret_cast<KeyT*>(keys.data_ptr());
  parallel_chunks(N, int64_t(1) << 16, [&](int64_t b, int64_t e) {
    for (int64_t i = b; i < e; ++i) kp[i] = static_cast<KeyT>(particle_hash<T, D>(p + i * D, g));
  });

  at::Tensor spos_t = at::empty({N * static_cast<int64_t>(sizeof(PackedPos<T, D>))}, opt.dtype(at::kByte));
  auto* sp = reinterpret_cast<PackedPos<T, D>*>(spos_t.data_ptr<uint8_t>());
  int64_t* op = call.order.data_ptr<int64_t>();
  auto place = [&](int64_t d, int64_t src) {
    op[d] = src;
    sp[d] = pack<T, D>(p + src * D);
  };
  at::Tensor off_t;
  const bool counting = num_hashes <= 8 * N + (int64_t(1) << 20) && !force_sort;
  if (counting) {
    // stable counting sort: counts of key k in off[k + 2], prefix sums so that off[k + 1] is the
    // start of cell k, scatter in input order with off[k + 1] as cell k's cursor; afterwards
    // off[k + 1] is the end of cell k, i.e. off[k] the start of cell k for every k.
    off_t = at::empty({num_hashes + 2}, opt.dtype(at::kInt));
    int32_t* off = off_t.data_ptr<int32_t>();
    std::memset(off, 0, sizeof(int32_t) * static_cast<size_t>(num_hashes + 2));
    for (int64_t i = 0; i < N; ++i) ++off[static_cast<int64_t>(kp[i]) + 2];
    for (int64_t m = 2; m <= num_hashes + 1; ++m) off[m] += off[m - 1];
    for (int64_t i = 0; i < N; ++i) place(off[static_cast<int64_t>(kp[i]) + 1]++, i);
  } else {
    auto sorted = at::sort(keys.to(at::kLong), /*stable=*/true, /*dim=*/0, /*descending=*/false);
    const at::Tensor skey = std::get<0>(sorted).contiguous();
    const at::Tensor sval = std::get<1>(sorted).contiguous();
    const int64_t* sk = skey.data_ptr<int64_t>();
    const int64_t* sv = sval.data_ptr<int64_t>();
    off_t = at::empty({num_hashes + 1}, opt.dtype(at::kInt));
    int32_t* off = off_t.data_ptr<int32_t>();
    // off[k] = first sorted index with key >= k, for every k (filled run by run)
    int64_t k = 0;
    for (int64_t i = 0; i < N; ++i) {
      for (; k <= sk[i]; ++k) off[k] = static_cast<int32_t>(i);
      place(i, sv[i]);
    }
    for (; k <= num_hashes; ++k) off[k] = static_cast<int32_t>(N);
  }
  const int32_t* off = off_t.data_ptr<int32_t>();
  std::atomic<bool> flag{false};
  int64_t* ip = call.idx.data_ptr<int64_t>();
  int64_t* cp = call.count.data_ptr<int64_t>();
  parallel_chunks(N, 2048, [&](int64_t b, int64_t e) {
    bool local = false;
    if (g.any_periodic) cpu_rows<T, D, true>(b, e, sp, off, g, ip, cp, &local);
    else cpu_rows<T, D, false>(b, e, sp, off, g, ip, cp, &local);
    if (local) flag.store(true);
  });
  if (flag.load()) call.over.fill_(true);
}

// Serial mirror of the CUDA pipeline on the CPU: the shared finish_sort_one and neighbor_row
// (the functions the kernels call), with at::sort(stable) in place of CUB's radix sort.
template <typename T, int D>
void run_mirror(std::integral_constant<int, D>, const Grid<T>& g, Call& call) {
  const int64_t N = g.N, K = g.K, num_hashes = call.num_hashes;
  auto opt = call.pos.options();
  at::Tensor keys = at::empty({N}, opt.dtype(at::kLong));
  at::Tensor cstart = at::zeros({num_hashes}, opt.dtype(at::kInt));
  at::Tensor cend = at::zeros({num_hashes}, opt.dtype(at::kInt));
  const T* p = call.pos.data_ptr<T>();
  int64_t* kp = keys.data_ptr<int64_t>();
  for (int64_t i = 0; i < N; ++i) kp[i] = static_cast<int64_t>(particle_hash<T, D>(p + i * D, g));
  auto sorted = at::sort(keys, /*stable=*/true, /*dim=*/0, /*descending=*/false);
  const at::Tensor skey = std::get<0>(sorted).contiguous();
  const at::Tensor sval = std::get<1>(sorted).contiguous();
  at::Tensor spos = at::empty({N * static_cast<int64_t>(sizeof(PackedPos<T, D>))}, opt.dtype(at::kByte));
  auto* sp = reinterpret_cast<PackedPos<T, D>*>(spos.data_ptr<uint8_t>());
  for (int64_t i = 0; i < N; ++i)
    finish_sort_one<T, D>(i, skey.data_ptr<int64_t>(), sval.data_ptr<int64_t>(), p, N, cstart.data_ptr<int32_t>(),
                          cend.data_ptr<int32_t>(), call.order.data_ptr<int64_t>(), sp);
  bool flag = false;
  for (int64_t i = 0; i < N; ++i)
    neighbor_row<T, D, int64_t>(i, sp, cstart.data_ptr<int32_t>(), cend.data_ptr<int32_t>(), g,
                                call.idx.data_ptr<int64_t>() + i * K, call.count.data_ptr<int64_t>(), &flag);
  if (flag) call.over.fill_(true);
}

Result cell_list_cpu(const at::Tensor& pos, at::ArrayRef<double> lo, at::ArrayRef<double> cell_size,
                     at::ArrayRef<double> box, at::IntArrayRef shape, at::IntArrayRef periodic, int64_t morton_bits,
                     int64_t num_hashes, double rc2, int64_t K, int64_t S, c10::string_view method) {
  TORCH_CHECK(pos.device().is_cpu(), "cell_list_cpu: CPU tensor expected");
  const bool mirror = method == "mirror", sort = method == "sort";
  TORCH_CHECK(mirror || sort || method == "auto", "cell_list: method must be auto, sort or mirror on the CPU, got '",
              std::string(method.data(), method.size()), "'");
  const bool wide = wide_keys(num_hashes);
  return cell_list_common(pos, lo, cell_size, box, shape, periodic, morton_bits, num_hashes, rc2, K, S,
                          [&](auto dim_tag, const auto& g, Call& call) {
                            if (mirror) run_mirror(dim_tag, g, call);
                            else if (wide) run_cpu<uint64_t>(dim_tag, g, call, sort);
                            else run_cpu<uint32_t>(dim_tag, g, call, sort);
                          });
}

}  // namespace torchsph_nbr

TORCHSPH_LIBRARY_IMPL(TORCHSPH_NS, CPU, m) { m.impl("cell_list", &torchsph_nbr::cell_list_cpu); }
