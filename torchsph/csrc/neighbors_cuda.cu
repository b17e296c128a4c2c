// cell_list on CUDA devices: hash -> stable radix sort -> cell start/end -> bounded lists.
//
// One kernel hashes; CUB's stable radix sort orders the keys over the needed bits only; one
// kernel marks cell start/end where sorted keys change (finish_sort_one) and one builds one
// neighbour row per thread (neighbor_row; both in neighbors.h, shared with the CPU build).
// Built with --fmad=false so that no product is fused into an FMA: the arithmetic is then the
// same as the elementwise torch ops of the reference.
// Write paths of the rows (op argument method): "staged" builds a block's rows in shared memory
// and writes them out coalesced, "direct" writes each row from its thread; "auto" is staged
// when its shared memory fits in the default 48 KB (K <= 95), direct otherwise.
#include <c10/cuda/CUDAException.h>
#include <c10/cuda/CUDAGuard.h>
#include <c10/cuda/CUDAStream.h>
#include <torch/library.h>

#include <cub/device/device_radix_sort.cuh>
#include <string>

#include "neighbors_args.h"

namespace torchsph_nbr {

constexpr int kThreads = 256;

template <typename T, int D, typename KeyT>
__global__ void __launch_bounds__(kThreads) hash_kernel(const T* __restrict__ pos, Grid<T> g,
                                                        KeyT* __restrict__ keys, int32_t* __restrict__ vals) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= g.N) return;
  T p[D];
#pragma unroll
  for (int a = 0; a < D; ++a) p[a] = pos[i * D + a];
  keys[i] = static_cast<KeyT>(particle_hash<T, D>(p, g));
  vals[i] = static_cast<int32_t>(i);
}

template <typename T, int D, typename KeyT>
__global__ void __launch_bounds__(kThreads) finish_sort_kernel(const KeyT* __restrict__ skey,
                                                               const int32_t* __restrict__ sval,
                                                               const T* __restrict__ pos, int64_t N,
                                                               int32_t* cstart, int32_t* cend,
                                                               int64_t* __restrict__ order,
                                                               PackedPos<T, D>* __restrict__ spos) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= N) return;
  finish_sort_one<T, D>(i, skey, sval, pos, N, cstart, cend, order, spos);
}

// Direct variant: each thread writes its own output row (rows are K * 8 bytes apart, so a warp's
// stores touch 32 sectors each; L2 merges them).
template <typename T, int D>
__global__ void __launch_bounds__(kThreads) neighbor_kernel(const PackedPos<T, D>* __restrict__ spos,
                                                            const int32_t* __restrict__ cstart,
                                                            const int32_t* __restrict__ cend, Grid<T> g,
                                                            int64_t* __restrict__ idx,
                                                            int64_t* __restrict__ count, bool* cell_overflow) {
  const int64_t i = static_cast<int64_t>(blockIdx.x) * blockDim.x + threadIdx.x;
  if (i >= g.N) return;
  neighbor_row<T, D, int64_t>(i, spos, cstart, cend, g, idx + i * g.K, count, cell_overflow);
}

// Staged variant: rows are built as int32 in shared memory (row stride K + 1 words, against bank
// conflicts), then the block's contiguous slab of idx (kStagedThreads * K int64) is written
// with consecutive threads on consecutive elements.
constexpr int kStagedThreads = 128;
constexpr int64_t kStagedMaxSmem = 48 * 1024;

template <typename T, int D>
__global__ void __launch_bounds__(kStagedThreads) neighbor_kernel_staged(
    const PackedPos<T, D>* __restrict__ spos, const int32_t* __restrict__ cstart,
    const int32_t* __restrict__ cend, Grid<T> g, int64_t* __restrict__ idx, int64_t* __restrict__ count,
    bool* cell_overflow) {
  extern __shared__ int32_t stage[];
  const int64_t K = g.K;
  const int64_t first = static_cast<int64_t>(blockIdx.x) * kStagedThreads;
  const int64_t i = first + threadIdx.x;
  if (i < g.N) neighbor_row<T, D, int32_t>(i, spos, cstart, cend, g, stage + threadIdx.x * (K + 1), count, cell_overflow);
  __syncthreads();
  const int rows = static_cast<int>(g.N - first < kStagedThreads ? g.N - first : kStagedThreads);
  const int k32 = static_cast<int>(K);
  const int total = rows * k32;
  int64_t* out = idx + first * K;
  for (int e = threadIdx.x; e < total; e += kStagedThreads) {
    const int r = e / k32;
    out[e] = static_cast<int64_t>(stage[r * (k32 + 1) + (e - r * k32)]);
  }
}

// Which write path for ``method``: "auto" staged when its shared memory fits in the default
// 48 KB, else direct; "direct"; "staged" (raising the kernel's dynamic shared-memory limit, up to
// what the device allows, else direct).
inline bool use_staged(int64_t K, c10::string_view method, size_t* smem) {
  *smem = static_cast<size_t>(kStagedThreads * (K + 1) * 4);
  if (method == "direct") return false;
  if (method == "staged") {
    int dev = 0, optin = 0;
    C10_CUDA_CHECK(cudaGetDevice(&dev));
    C10_CUDA_CHECK(cudaDeviceGetAttribute(&optin, cudaDevAttrMaxSharedMemoryPerBlockOptin, dev));
    return *smem <= static_cast<size_t>(optin);
  }
  return *smem <= static_cast<size_t>(kStagedMaxSmem);
}

inline int end_bit_for(int64_t num_hashes) {
  int bits = 1;
  while (bits < 63 && (int64_t(1) << bits) < num_hashes) ++bits;
  return bits;
}

template <typename KeyT, typename T, int D>
void run_cuda(std::integral_constant<int, D>, const Grid<T>& g, Call& call, c10::string_view method) {
  const int64_t N = g.N, num_hashes = call.num_hashes;
  const at::Tensor& pos = call.pos;
  cudaStream_t stream = c10::cuda::getCurrentCUDAStream().stream();
  auto opt = pos.options();
  const auto key_dtype = sizeof(KeyT) == 4 ? at::kInt : at::kLong;
  at::Tensor keys = at::empty({N}, opt.dtype(key_dtype)), skeys = at::empty({N}, opt.dtype(key_dtype));
  at::Tensor vals = at::empty({N}, opt.dtype(at::kInt)), svals = at::empty({N}, opt.dtype(at::kInt));
  at::Tensor cstart = at::zeros({num_hashes}, opt.dtype(at::kInt));
  at::Tensor cend = at::zeros({num_hashes}, opt.dtype(at::kInt));
  at::Tensor spos = at::empty({N * static_cast<int64_t>(sizeof(PackedPos<T, D>))}, opt.dtype(at::kByte));
  auto* kp = reinterpret_cast<KeyT*>(keys.data_ptr());
  auto* skp = reinterpret_cast<KeyT*>(skeys.data_ptr());
  auto* sp = reinterpret_cast<PackedPos<T, D>*>(spos.data_ptr<uint8_t>());
  const unsigned blocks = static_cast<unsigned>((N + kThreads - 1) / kThreads);

  hash_kernel<T, D, KeyT><<<blocks, kThreads, 0, stream>>>(pos.data_ptr<T>(), g, kp, vals.data_ptr<int32_t>());
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  const int end_bit = end_bit_for(num_hashes);
  size_t temp_bytes = 0;
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(nullptr, temp_bytes, kp, skp, vals.data_ptr<int32_t>(),
                                                 svals.data_ptr<int32_t>(), static_cast<int>(N), 0, end_bit,
                                                 stream));
  at::Tensor temp = at::empty({static_cast<int64_t>(temp_bytes) + 1}, opt.dtype(at::kByte));
  C10_CUDA_CHECK(cub::DeviceRadixSort::SortPairs(temp.data_ptr(), temp_bytes, kp, skp, vals.data_ptr<int32_t>(),
                                                 svals.data_ptr<int32_t>(), static_cast<int>(N), 0, end_bit,
                                                 stream));

  finish_sort_kernel<T, D, KeyT><<<blocks, kThreads, 0, stream>>>(
      skp, svals.data_ptr<int32_t>(), pos.data_ptr<T>(), N, cstart.data_ptr<int32_t>(),
      cend.data_ptr<int32_t>(), call.order.data_ptr<int64_t>(), sp);
  C10_CUDA_KERNEL_LAUNCH_CHECK();

  size_t smem = 0;
  if (use_staged(g.K, method, &smem)) {
    const unsigned sblocks = static_cast<unsigned>((N + kStagedThreads - 1) / kStagedThreads);
    if (smem > static_cast<size_t>(kStagedMaxSmem))
      C10_CUDA_CHECK(cudaFuncSetAttribute(neighbor_kernel_staged<T, D>,
                                          cudaFuncAttributeMaxDynamicSharedMemorySize, static_cast<int>(smem)));
    neighbor_kernel_staged<T, D><<<sblocks, kStagedThreads, smem, stream>>>(
        sp, cstart.data_ptr<int32_t>(), cend.data_ptr<int32_t>(), g, call.idx.data_ptr<int64_t>(),
        call.count.data_ptr<int64_t>(), call.over.data_ptr<bool>());
  } else {
    neighbor_kernel<T, D><<<blocks, kThreads, 0, stream>>>(sp, cstart.data_ptr<int32_t>(), cend.data_ptr<int32_t>(),
                                                           g, call.idx.data_ptr<int64_t>(),
                                                           call.count.data_ptr<int64_t>(), call.over.data_ptr<bool>());
  }
  C10_CUDA_KERNEL_LAUNCH_CHECK();
}

Result cell_list_cuda(const at::Tensor& pos, at::ArrayRef<double> lo, at::ArrayRef<double> cell_size,
                      at::ArrayRef<double> box, at::IntArrayRef shape, at::IntArrayRef periodic, int64_t morton_bits,
                      int64_t num_hashes, double rc2, int64_t K, int64_t S, c10::string_view method) {
  TORCH_CHECK(pos.is_cuda(), "cell_list_cuda: CUDA tensor expected");
  TORCH_CHECK(method == "auto" || method == "direct" || method == "staged",
              "cell_list: method must be auto, direct or staged on CUDA devices, got '",
              std::string(method.data(), method.size()), "'");
  const c10::cuda::CUDAGuard guard(pos.device());
  const bool wide = wide_keys(num_hashes);
  return cell_list_common(pos, lo, cell_size, box, shape, periodic, morton_bits, num_hashes, rc2, K, S,
                          [&](auto dim_tag, const auto& g, Call& call) {
                            if (wide) run_cuda<uint64_t>(dim_tag, g, call, method);
                            else run_cuda<uint32_t>(dim_tag, g, call, method);
                          });
}

}  // namespace torchsph_nbr

TORCHSPH_LIBRARY_IMPL(TORCHSPH_NS, CUDA, m) { m.impl("cell_list", &torchsph_nbr::cell_list_cuda); }
