// Native CPU kernels for the sparse 3D convolutions (docs/design.md §5, "The native sparse path").
//
// Registered as torch ops `lirafusion::*` (TORCH_LIBRARY, no pybind: the library loads with
// torch.ops.load_library and compiles in well under a minute). Everything parallel runs through
// at::parallel_for, so it follows torch.set_num_threads, and every parallel loop writes disjoint
// output rows in a fixed chunking that does not depend on the thread count: results are the same
// bits at 1 and 2 threads.
//
// Rulebooks: an open-addressing hash of int64 voxel keys -> int32 row, filled serially (a 120k
// voxel frame inserts in ~2 ms) and probed in parallel. Tables are int32 (M, K) with the sentinel
// n_in ("no neighbour"), the layout the pure-torch reference uses.
//
// Convolution: per chunk of output rows (sized to stay in L2), per kernel offset, gather only the
// rows whose neighbour is active, one small GEMM with that offset's weight, and add into an fp32
// accumulator of the chunk. Only the real pairs are multiplied (the reference gather-GEMM multiplies
// a zero row for every inactive neighbour: 1.8x the real work at 0.1 m, 3.9x at 0.2 m voxels).

#include <ATen/ATen.h>
#include <ATen/OpMathType.h>
#include <ATen/Parallel.h>
#include <ATen/core/LegacyTypeDispatch.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

// splitmix64's finaliser: voxel keys are dense and regular, a plain modulo would cluster them.
inline uint64_t mix(uint64_t x) {
  x ^= x >> 30;
  x *= 0xbf58476d1ce4e5b9ULL;
  x ^= x >> 27;
  x *= 0x94d049bb133111ebULL;
  x ^= x >> 31;
  return x;
}

// One 8-byte slot per entry, key and row packed (key < 2^40, row < 2^24): a probe touches one
// cache line, where separate key and row arrays cost two misses per hit (SubM rulebook of 120k
// voxels: the probes are most of its time).
constexpr int kRowBits = 24;
constexpr int64_t kMaxRows = int64_t{1} << kRowBits;
constexpr int64_t kMaxKey = int64_t{1} << (64 - kRowBits);
constexpr uint64_t kFree = ~uint64_t{0};
// Output grids up to this many cells (128 MiB of int32) get a dense rank grid in the strided
// builder: the paper's first downsampling, 21 x 512 x 512, holds 5 frames; larger ones use a hash.
constexpr int64_t kDenseCells = int64_t{1} << 25;

struct KeyIndex {
  std::vector<uint64_t> slots;
  uint64_t mask = 0;

  explicit KeyIndex(int64_t n) {
    TORCH_CHECK(n < kMaxRows, "lirafusion: more than 2^24 sites in one rulebook");
    uint64_t cap = 16;
    while (cap < static_cast<uint64_t>(n) * 2 + 1) cap <<= 1;  // load <= 0.5: short probe runs
    slots.assign(cap, kFree);
    mask = cap - 1;
  }

  // Returns the row already stored under `key`, or stores `row` and returns -1 (key < kMaxKey).
  int32_t insert(int64_t key, int32_t row) {
    uint64_t slot = mix(static_cast<uint64_t>(key)) & mask;
    while (true) {
      const uint64_t v = slots[slot];
      if (v == kFree) {
        slots[slot] = (static_cast<uint64_t>(key) << kRowBits) | static_cast<uint64_t>(row);
        return -1;
      }
      if (static_cast<int64_t>(v >> kRowBits) == key) return static_cast<int32_t>(v & (kMaxRows - 1));
      slot = (slot + 1) & mask;
    }
  }

  // Double the table when it passes half full (for callers that cannot size it up front).
  void reserve_for(int64_t entries) {
    if (static_cast<uint64_t>(entries) * 2 + 1 <= mask + 1) return;
    std::vector<uint64_t> old;
    old.swap(slots);
    slots.assign((mask + 1) * 2, kFree);
    mask = slots.size() - 1;
    for (uint64_t v : old) {
      if (v == kFree) continue;
      uint64_t slot = mix(v >> kRowBits) & mask;
      while (slots[slot] != kFree) slot = (slot + 1) & mask;
      slots[slot] = v;
    }
  }

  int32_t find(int64_t key) const {
    uint64_t slot = mix(static_cast<uint64_t>(key)) & mask;
    while (true) {
      const uint64_t v = slots[slot];
      if (v == kFree) return -1;
      if (static_cast<int64_t>(v >> kRowBits) == key) return static_cast<int32_t>(v & (kMaxRows - 1));
      slot = (slot + 1) & mask;
    }
  }
};

std::vector<int64_t> triple(at::IntArrayRef v, const char* name) {
  TORCH_CHECK(v.size() == 3, "lirafusion: ", name, " must have 3 entries (z, y, x), got ", v.size());
  return {v[0], v[1], v[2]};
}

at::Tensor coords_i64(const at::Tensor& coords) {
  TORCH_CHECK(coords.device().is_cpu(), "lirafusion: native rulebooks need CPU coords");
  TORCH_CHECK(coords.dim() == 2 && coords.size(1) == 4, "lirafusion: coords must be (N, 4) batch, z, y, x");
  TORCH_CHECK(coords.size(0) < (int64_t{1} << 31) - 1, "lirafusion: more than 2^31 voxels");
  return coords.to(at::kLong).contiguous();
}

void check_in_grid(const int64_t* c, int64_t n, const std::vector<int64_t>& shape) {
  for (int64_t i = 0; i < n; ++i) {
    const int64_t* r = c + 4 * i;
    if (r[0] < 0 || r[1] < 0 || r[2] < 0 || r[3] < 0 || r[1] >= shape[0] || r[2] >= shape[1] || r[3] >= shape[2]) {
      TORCH_CHECK(false, "lirafusion:outside: site ", i, " at (", r[0], ", ", r[1], ", ", r[2], ", ", r[3],
                  ") is outside the grid (", shape[0], ", ", shape[1], ", ", shape[2], ")");
    }
  }
}

// Row-major key of (b, z, y, x) in a (B, D, H, W) grid.
inline int64_t linear_key(int64_t b, int64_t z, int64_t y, int64_t x, int64_t d, int64_t h, int64_t w) {
  return ((b * d + z) * h + y) * w + x;
}

// Chunks of rows: fixed by the problem size only, never by the thread count (bitwise determinism).
int64_t chunk_rows(int64_t c_in, int64_t c_out) {
  const int64_t bytes_per_row = 4 * (c_in + 2 * c_out);
  return std::clamp<int64_t>((512 * 1024) / bytes_per_row, 256, 8192);
}

}  // namespace

// Submanifold (stride 1, odd kernel) rulebook: gather[m, k] = the site at offset k of site m, or n.
at::Tensor subm_rulebook(const at::Tensor& coords_in, at::IntArrayRef spatial_shape, at::IntArrayRef kernel_size,
                         bool check) {
  const auto shape = triple(spatial_shape, "spatial_shape");
  const auto ks = triple(kernel_size, "kernel_size");
  for (auto k : ks) TORCH_CHECK(k % 2 == 1, "lirafusion: submanifold conv needs odd kernel sizes");
  at::Tensor coords = coords_i64(coords_in);
  const int64_t n = coords.size(0);
  const int64_t kvol = ks[0] * ks[1] * ks[2];
  at::Tensor gather = at::full({n, kvol}, n, coords.options().dtype(at::kInt));
  if (n == 0) return gather;
  const int64_t* c = coords.data_ptr<int64_t>();
  if (check) check_in_grid(c, n, shape);
  // Keys in the grid padded by the kernel radius: a neighbour is key + delta(k), never wrapping.
  const int64_t rz = ks[0] / 2, ry = ks[1] / 2, rx = ks[2] / 2;
  const int64_t d = shape[0] + 2 * rz, h = shape[1] + 2 * ry, w = shape[2] + 2 * rx;
  int64_t batches = 0;
  for (int64_t i = 0; i < n; ++i) batches = std::max(batches, c[4 * i] + 1);
  TORCH_CHECK(batches * d * h * w < kMaxKey, "lirafusion: grid too large for native voxel keys");
  std::vector<int64_t> keys(n);
  KeyIndex index(n);
  for (int64_t i = 0; i < n; ++i) {
    const int64_t* r = c + 4 * i;
    keys[i] = linear_key(r[0], r[1] + rz, r[2] + ry, r[3] + rx, d, h, w);
    const int32_t prev = index.insert(keys[i], static_cast<int32_t>(i));
    // Duplicates are always refused: a second site under one key would make the table ambiguous.
    TORCH_CHECK(prev < 0, "lirafusion:duplicate: sites ", prev, " and ", i, " share the coordinates (", r[0], ", ",
                r[1], ", ", r[2], ", ", r[3], ")");
  }
  std::vector<int64_t> delta(kvol);
  for (int64_t kz = 0; kz < ks[0]; ++kz)
    for (int64_t ky = 0; ky < ks[1]; ++ky)
      for (int64_t kx = 0; kx < ks[2]; ++kx)
        delta[(kz * ks[1] + ky) * ks[2] + kx] = ((kz - rz) * h + (ky - ry)) * w + (kx - rx);
  const int64_t centre = kvol / 2;
  int32_t* g = gather.data_ptr<int32_t>();
  // Site i sees j at offset k exactly when j sees i at K-1-k: probe the offsets before the centre
  // and write both entries. Rows are written by several chunks (the mirrored entry), but every
  // entry (j, K-1-k) has exactly one writer, i, so there is no race.
  at::parallel_for(0, n, 2048, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      g[i * kvol + centre] = static_cast<int32_t>(i);
      for (int64_t k = 0; k < centre; ++k) {
        const int32_t j = index.find(keys[i] + delta[k]);
        if (j >= 0) {
          g[i * kvol + k] = j;
          g[static_cast<int64_t>(j) * kvol + (kvol - 1 - k)] = static_cast<int32_t>(i);
        }
      }
    }
  });
  return gather;
}

// Regular (strided) sparse conv rulebook. Returns (out_coords (M, 4) int64 sorted by key,
// gather (M, K) int32 with sentinel n, scatter (N, K) int32 with sentinel M).
std::tuple<at::Tensor, at::Tensor, at::Tensor> strided_rulebook(const at::Tensor& coords_in,
                                                                at::IntArrayRef spatial_shape,
                                                                at::IntArrayRef kernel_size, at::IntArrayRef stride,
                                                                at::IntArrayRef padding, at::IntArrayRef out_shape_in,
                                                                bool check) {
  const auto shape = triple(spatial_shape, "spatial_shape");
  const auto ks = triple(kernel_size, "kernel_size");
  const auto st = triple(stride, "stride");
  const auto pad = triple(padding, "padding");
  const auto out_shape = triple(out_shape_in, "out_shape");
  at::Tensor coords = coords_i64(coords_in);
  const int64_t n = coords.size(0);
  const int64_t kvol = ks[0] * ks[1] * ks[2];
  const int64_t* c = coords.data_ptr<int64_t>();
  if (check && n > 0) {
    check_in_grid(c, n, shape);
    KeyIndex seen(n);
    for (int64_t i = 0; i < n; ++i) {
      const int64_t* r = c + 4 * i;
      const int32_t prev = seen.insert(linear_key(r[0], r[1], r[2], r[3], shape[0], shape[1], shape[2]),
                                       static_cast<int32_t>(i));
      TORCH_CHECK(prev < 0, "lirafusion:duplicate: sites ", prev, " and ", i, " share the coordinates (", r[0], ", ",
                  r[1], ", ", r[2], ", ", r[3], ")");
    }
  }
  if (n == 0) {
    return {at::empty({0, 4}, coords.options()), at::empty({0, kvol}, coords.options().dtype(at::kInt)),
            at::empty({0, kvol}, coords.options().dtype(at::kInt))};
  }
  for (int a = 0; a < 3; ++a) TORCH_CHECK(ks[a] <= 8, "lirafusion: kernel sizes above 8 are not supported natively");
  int64_t batches = 0;
  for (int64_t i = 0; i < n; ++i) batches = std::max(batches, c[4 * i] + 1);
  const int64_t cells = batches * out_shape[0] * out_shape[1] * out_shape[2];
  TORCH_CHECK(cells < kMaxKey, "lirafusion: grid too large for native voxel keys");
  // Calls fn(k, output key) for every offset k through which input i reaches an output: input i feeds
  // p = (i + pad - k) / stride where that is whole and inside the output grid (spconv's SparseConv3d).
  auto for_each_output = [&](int64_t i, auto&& fn) {
    const int64_t* r = c + 4 * i;
    int64_t pos[3][8];
    for (int a = 0; a < 3; ++a) {
      for (int64_t k = 0; k < ks[a]; ++k) {
        const int64_t numer = r[1 + a] + pad[a] - k;
        pos[a][k] = (numer >= 0 && numer % st[a] == 0 && numer < out_shape[a] * st[a]) ? numer / st[a] : -1;
      }
    }
    for (int64_t kz = 0; kz < ks[0]; ++kz) {
      if (pos[0][kz] < 0) continue;
      for (int64_t ky = 0; ky < ks[1]; ++ky) {
        if (pos[1][ky] < 0) continue;
        for (int64_t kx = 0; kx < ks[2]; ++kx) {
          if (pos[2][kx] < 0) continue;
          fn((kz * ks[1] + ky) * ks[2] + kx,
             linear_key(r[0], pos[0][kz], pos[1][ky], pos[2][kx], out_shape[0], out_shape[1], out_shape[2]));
        }
      }
    }
  };
  auto decode = [&](int64_t key, int64_t* o) {
    o[3] = key % out_shape[2];
    key /= out_shape[2];
    o[2] = key % out_shape[1];
    key /= out_shape[1];
    o[1] = key % out_shape[0];
    o[0] = key / out_shape[0];
  };
  at::Tensor out_coords, gather, scatter;
  auto fill_tables = [&](int64_t m, auto&& rank_of) {
    TORCH_CHECK(m < (int64_t{1} << 31) - 1, "lirafusion: more than 2^31 output sites");
    gather = at::full({m, kvol}, n, coords.options().dtype(at::kInt));
    scatter = at::full({n, kvol}, m, coords.options().dtype(at::kInt));
    int32_t* g = gather.data_ptr<int32_t>();
    int32_t* s = scatter.data_ptr<int32_t>();
    // One (output, offset) pair has exactly one input (the offset fixes it): no two writers.
    at::parallel_for(0, n, 2048, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i) {
        for_each_output(i, [&](int64_t k, int64_t key) {
          const int32_t o = rank_of(key);
          s[i * kvol + k] = o;
          g[static_cast<int64_t>(o) * kvol + k] = static_cast<int32_t>(i);
        });
      }
    });
  };
  if (cells <= kDenseCells) {
    // A dense rank grid over the output: mark, number the marks in key order (the sorted order the
    // torch builder's unique gives), look up. No hash, no sort; 4 bytes per output cell.
    std::vector<int32_t> grid(static_cast<size_t>(cells), 0);
    int32_t* gp = grid.data();
    at::parallel_for(0, n, 2048, [&](int64_t begin, int64_t end) {
      for (int64_t i = begin; i < end; ++i)
        for_each_output(i, [&](int64_t, int64_t key) { __atomic_store_n(gp + key, 1, __ATOMIC_RELAXED); });
    });
    constexpr int64_t kBlock = int64_t{1} << 16;
    const int64_t blocks = (cells + kBlock - 1) / kBlock;
    std::vector<int64_t> first(blocks + 1, 0);
    at::parallel_for(0, blocks, 1, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) {
        int64_t count = 0;
        for (int64_t cell = b * kBlock, stop = std::min(cells, cell + kBlock); cell < stop; ++cell) count += gp[cell] != 0;
        first[b + 1] = count;
      }
    });
    for (int64_t b = 0; b < blocks; ++b) first[b + 1] += first[b];
    const int64_t m = first[blocks];
    out_coords = at::empty({m, 4}, coords.options());
    int64_t* oc = out_coords.data_ptr<int64_t>();
    at::parallel_for(0, blocks, 1, [&](int64_t begin, int64_t end) {
      for (int64_t b = begin; b < end; ++b) {
        int64_t r = first[b];
        for (int64_t cell = b * kBlock, stop = std::min(cells, cell + kBlock); cell < stop; ++cell) {
          if (gp[cell] != 0) {
            gp[cell] = static_cast<int32_t>(r + 1);
            decode(cell, oc + 4 * r);
            ++r;
          }
        }
      }
    });
    fill_tables(m, [&](int64_t key) { return gp[key] - 1; });
  } else {
    // Too large a grid to hold densely: unique keys through a hash, sorted, then ranked.
    int64_t candidates = 0;
    for (int64_t i = 0; i < n; ++i) for_each_output(i, [&](int64_t, int64_t) { ++candidates; });
    KeyIndex seen(candidates);
    std::vector<int64_t> unique;
    unique.reserve(static_cast<size_t>(candidates));
    for (int64_t i = 0; i < n; ++i)
      for_each_output(i, [&](int64_t, int64_t key) {
        if (seen.insert(key, 0) < 0) unique.push_back(key);
      });
    std::sort(unique.begin(), unique.end());
    const int64_t m = static_cast<int64_t>(unique.size());
    KeyIndex rank(m);
    for (int64_t r = 0; r < m; ++r) rank.insert(unique[r], static_cast<int32_t>(r));
    out_coords = at::empty({m, 4}, coords.options());
    int64_t* oc = out_coords.data_ptr<int64_t>();
    at::parallel_for(0, m, 4096, [&](int64_t begin, int64_t end) {
      for (int64_t r = begin; r < end; ++r) decode(unique[r], oc + 4 * r);
    });
    fill_tables(m, [&](int64_t key) { return rank.find(key); });
  }
  return {out_coords, gather, scatter};
}

namespace {

template <typename scalar_t>
void gather_rows(const scalar_t* src, int64_t channels, const int32_t* rows, int64_t count, scalar_t* dst) {
  const size_t bytes = sizeof(scalar_t) * channels;
  for (int64_t r = 0; r < count; ++r) std::memcpy(dst + r * channels, src + static_cast<int64_t>(rows[r]) * channels, bytes);
}

template <typename scalar_t, typename acc_t>
void add_rows(const scalar_t* src, int64_t channels, const int32_t* rows, int64_t count, acc_t* acc) {
  for (int64_t r = 0; r < count; ++r) {
    const scalar_t* s = src + r * channels;
    acc_t* a = acc + static_cast<int64_t>(rows[r]) * channels;
    for (int64_t ch = 0; ch < channels; ++ch) a[ch] += static_cast<acc_t>(s[ch]);
  }
}

template <typename scalar_t>
void conv_forward_impl(const at::Tensor& features, const at::Tensor& weight, const at::Tensor& table, int64_t identity,
                       at::Tensor& out) {
  using acc_t = at::opmath_type<scalar_t>;  // fp32 for bf16 / fp16, else the type itself
  const int64_t m = table.size(0), kvol = table.size(1);
  const int64_t n = features.size(0), c_in = features.size(1), c_out = weight.size(2);
  const scalar_t* x = features.data_ptr<scalar_t>();
  const int32_t* t = table.data_ptr<int32_t>();
  scalar_t* y = out.data_ptr<scalar_t>();
  const int64_t rows = chunk_rows(c_in, c_out);
  const int64_t n_chunks = (m + rows - 1) / rows;
  at::parallel_for(0, n_chunks, 1, [&](int64_t cb, int64_t ce) {
    // Pool threads do not inherit the caller's grad mode: dispatch straight to the kernels (the
    // autograd.Function around these ops owns the gradients; it also skips ~1 us per small GEMM).
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    const auto opts = features.options();
    at::Tensor a = at::empty({rows, c_in}, opts);
    at::Tensor p = at::empty({rows, c_out}, opts);
    std::vector<acc_t> acc(static_cast<size_t>(rows * c_out));
    std::vector<int32_t> src(rows), dst(rows);
    for (int64_t chunk = cb; chunk < ce; ++chunk) {
      const int64_t start = chunk * rows, len = std::min(rows, m - start);
      std::fill(acc.begin(), acc.begin() + len * c_out, acc_t(0));
      for (int64_t k = 0; k < kvol; ++k) {
        int64_t count = 0;
        if (k == identity) {
          // SubM's centre offset reads every site itself: a plain GEMM on the contiguous rows.
          at::Tensor pk = p.narrow(0, 0, len);
          at::mm_out(pk, features.narrow(0, start, len), weight[k]);
          for (int64_t r = 0; r < len; ++r) dst[r] = static_cast<int32_t>(r);
          add_rows(p.data_ptr<scalar_t>(), c_out, dst.data(), len, acc.data());
          continue;
        }
        for (int64_t r = 0; r < len; ++r) {
          const int32_t j = t[(start + r) * kvol + k];
          if (j < n) {
            src[count] = j;
            dst[count] = static_cast<int32_t>(r);
            ++count;
          }
        }
        if (count == 0) continue;
        gather_rows(x, c_in, src.data(), count, a.data_ptr<scalar_t>());
        at::Tensor pk = p.narrow(0, 0, count);
        at::mm_out(pk, a.narrow(0, 0, count), weight[k]);
        add_rows(p.data_ptr<scalar_t>(), c_out, dst.data(), count, acc.data());
      }
      scalar_t* yo = y + start * c_out;
      for (int64_t i = 0; i < len * c_out; ++i) yo[i] = static_cast<scalar_t>(acc[i]);
    }
  });
}

// Fixed number of weight-gradient partial sums: groups of chunks summed in order, then the groups
// in order, so the result does not depend on how many threads ran them.
constexpr int64_t kWeightGradGroups = 8;

template <typename scalar_t>
void conv_weight_grad_impl(const at::Tensor& features, const at::Tensor& grad_out, const at::Tensor& table,
                           int64_t identity, at::Tensor& grad_weight) {
  using acc_t = at::opmath_type<scalar_t>;
  const auto acc_type = c10::CppTypeToScalarType<acc_t>::value;
  const int64_t m = table.size(0), kvol = table.size(1);
  const int64_t n = features.size(0), c_in = features.size(1), c_out = grad_out.size(1);
  const scalar_t* x = features.data_ptr<scalar_t>();
  const scalar_t* go = grad_out.data_ptr<scalar_t>();
  const int32_t* t = table.data_ptr<int32_t>();
  const int64_t rows = chunk_rows(c_in, c_out);
  const int64_t n_chunks = (m + rows - 1) / rows;
  const int64_t groups = std::min<int64_t>(kWeightGradGroups, std::max<int64_t>(n_chunks, 1));
  at::Tensor partial = at::zeros({groups, kvol, c_in, c_out}, features.options().dtype(acc_type));
  at::parallel_for(0, groups, 1, [&](int64_t gb, int64_t ge) {
    at::AutoDispatchBelowADInplaceOrView below_autograd;
    const auto aopts = features.options().dtype(acc_type);
    at::Tensor a = at::empty({rows, c_in}, aopts);
    at::Tensor b = at::empty({rows, c_out}, aopts);
    acc_t* ap = a.data_ptr<acc_t>();
    acc_t* bp = b.data_ptr<acc_t>();
    for (int64_t grp = gb; grp < ge; ++grp) {
      at::Tensor dw = partial[grp];
      const int64_t c0 = grp * n_chunks / groups, c1 = (grp + 1) * n_chunks / groups;
      for (int64_t chunk = c0; chunk < c1; ++chunk) {
        const int64_t start = chunk * rows, len = std::min(rows, m - start);
        for (int64_t k = 0; k < kvol; ++k) {
          int64_t count = 0;
          // Sums in fp32 whatever the input dtype: a bf16 weight gradient summed over 100k sites in
          // bf16 would keep ~3 significant digits of a sum of mostly cancelling terms.
          for (int64_t r = 0; r < len; ++r) {
            const int32_t j = (k == identity) ? static_cast<int32_t>(start + r) : t[(start + r) * kvol + k];
            if (j < n) {
              const scalar_t* xs = x + static_cast<int64_t>(j) * c_in;
              const scalar_t* gs = go + (start + r) * c_out;
              for (int64_t ch = 0; ch < c_in; ++ch) ap[count * c_in + ch] = static_cast<acc_t>(xs[ch]);
              for (int64_t ch = 0; ch < c_out; ++ch) bp[count * c_out + ch] = static_cast<acc_t>(gs[ch]);
              ++count;
            }
          }
          if (count == 0) continue;
          at::Tensor dwk = dw[k];
          dwk.addmm_(a.narrow(0, 0, count).t(), b.narrow(0, 0, count));
        }
      }
    }
  });
  // Group by group in order (a reduction kernel's order could follow the thread count).
  at::AutoDispatchBelowADInplaceOrView below_autograd;
  grad_weight.copy_(partial[0]);
  for (int64_t grp = 1; grp < groups; ++grp) grad_weight.add_(partial[grp]);
}

void check_conv_args(const at::Tensor& features, const at::Tensor& weight, const at::Tensor& table) {
  TORCH_CHECK(features.device().is_cpu(), "lirafusion: native sparse conv runs on CPU tensors only");
  TORCH_CHECK(features.dim() == 2 && weight.dim() == 3 && table.dim() == 2,
              "lirafusion: features (N, C_in), weight (K, C_in, C_out), table (M, K) expected");
  TORCH_CHECK(table.scalar_type() == at::kInt, "lirafusion: rulebook tables must be int32");
  TORCH_CHECK(weight.size(0) == table.size(1) && weight.size(1) == features.size(1),
              "lirafusion: weight ", weight.sizes(), " does not fit features ", features.sizes(), " and table ",
              table.sizes());
  TORCH_CHECK(weight.scalar_type() == features.scalar_type(), "lirafusion: weight and features dtypes differ");
}

}  // namespace

// out[m] = sum_k features[table[m, k]] @ weight[k] over the active entries (table == N: none);
// `identity` names the offset whose table column is arange (SubM's centre), or -1.
at::Tensor sparse_conv(const at::Tensor& features_in, const at::Tensor& weight_in, const at::Tensor& table_in,
                       int64_t identity) {
  at::Tensor features = features_in.contiguous(), weight = weight_in.contiguous(), table = table_in.contiguous();
  check_conv_args(features, weight, table);
  at::Tensor out = at::empty({table.size(0), weight.size(2)}, features.options());
  if (table.size(0) == 0) return out;
  TORCH_CHECK(identity < 0 || table.size(0) == features.size(0), "lirafusion: identity offset needs M == N");
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, features.scalar_type(), "sparse_conv", [&] {
    conv_forward_impl<scalar_t>(features, weight, table, identity, out);
  });
  return out;
}

// d weight[k] = sum over active (m, k) of features[table[m, k]]^T grad_out[m]: (K, C_in, C_out), summed
// and returned in fp32 for bf16 / fp16 inputs.
at::Tensor sparse_conv_weight_grad(const at::Tensor& features_in, const at::Tensor& grad_out_in,
                                   const at::Tensor& table_in, int64_t identity) {
  at::Tensor features = features_in.contiguous(), grad_out = grad_out_in.contiguous(), table = table_in.contiguous();
  TORCH_CHECK(features.scalar_type() == grad_out.scalar_type(), "lirafusion: features and grad dtypes differ");
  TORCH_CHECK(grad_out.size(0) == table.size(0), "lirafusion: grad_out rows must match the table");
  const auto acc_type = at::toOpMathType(features.scalar_type());
  at::Tensor grad_weight = at::zeros({table.size(1), features.size(1), grad_out.size(1)},
                                     features.options().dtype(acc_type));
  if (table.size(0) == 0) return grad_weight;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, features.scalar_type(), "sparse_conv_weight_grad", [&] {
    conv_weight_grad_impl<scalar_t>(features, grad_out, table, identity, grad_weight);
  });
  return grad_weight;
}


// Hard voxelization with mmdet3d's rules and the radar slot reservation (lirafusion/model/voxelize.py
// holds the torch reference and the rules). One pass numbers voxels in first-hit order through a
// hash of voxel keys, a second places each point in its slot: two linear walks over the points
// instead of the reference's sort, group scans and scatters.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> hard_voxelize(
    const at::Tensor& points_in, at::ArrayRef<double> voxel_size, at::ArrayRef<double> point_range,
    at::IntArrayRef grid, int64_t max_points, int64_t max_voxels, const c10::optional<at::Tensor>& radar_in) {
  TORCH_CHECK(points_in.device().is_cpu() && points_in.dim() == 2 && points_in.size(1) >= 3,
              "lirafusion: voxelize needs (N, C >= 3) CPU points");
  TORCH_CHECK(voxel_size.size() == 3 && point_range.size() == 6 && grid.size() == 3, "lirafusion: bad voxel geometry");
  TORCH_CHECK(max_points >= 1 && max_voxels >= 1, "lirafusion: caps must be >= 1");
  at::Tensor points = points_in.contiguous();
  const int64_t n = points.size(0), channels = points.size(1);
  at::Tensor radar_t;
  const bool* radar = nullptr;
  if (radar_in.has_value()) {
    radar_t = radar_in->contiguous();
    TORCH_CHECK(radar_t.scalar_type() == at::kBool && radar_t.numel() == n, "lirafusion: radar must be an (N,) bool mask");
    radar = radar_t.data_ptr<bool>();
  }
  const int64_t d = grid[0], h = grid[1], w = grid[2];
  TORCH_CHECK(d * h * w < kMaxKey, "lirafusion: grid too large for native voxel keys");
  TORCH_CHECK(n < kMaxRows, "lirafusion: more than 2^24 points in one sample");
  std::vector<int32_t> group_of(n, -1);
  std::vector<int64_t> group_key;
  std::vector<int32_t> n_lidar, n_radar;
  int64_t in_lidar = 0, in_radar = 0;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kBFloat16, at::kHalf, points.scalar_type(), "hard_voxelize_keys", [&] {
    const scalar_t* p = points.data_ptr<scalar_t>();
    // Sized for the voxels, not the points (a 665k-point frame hits ~120k voxels): a table that
    // stays in cache; LiDAR points in scan order often repeat the previous point's voxel.
    KeyIndex index(std::min<int64_t>(n, 1 << 16));
    int64_t last_key = -1;
    int32_t last_group = -1;
    const double grid_xyz[3] = {static_cast<double>(w), static_cast<double>(h), static_cast<double>(d)};
    for (int64_t i = 0; i < n; ++i) {
      int64_t cell[3];
      bool inside = true;
      for (int a = 0; a < 3; ++a) {
        // float64, as the reference: which voxel a point lands in must not hinge on float32 rounding.
        const double rel = (static_cast<double>(p[i * channels + a]) - point_range[a]) / voxel_size[a];
        if (!(rel >= 0 && rel < grid_xyz[a])) {  // also drops NaN and inf
          inside = false;
          break;
        }
        cell[a] = static_cast<int64_t>(std::floor(rel));
      }
      if (!inside) continue;
      const int64_t key = (cell[2] * h + cell[1]) * w + cell[0];
      int32_t grp = last_group;
      if (key != last_key) {
        const int32_t g = static_cast<int32_t>(group_key.size());
        index.reserve_for(g + 1);
        const int32_t prev = index.insert(key, g);
        grp = prev < 0 ? g : prev;
        if (prev < 0) {
          group_key.push_back(key);
          n_lidar.push_back(0);
          n_radar.push_back(0);
        }
        last_key = key;
        last_group = grp;
      }
      group_of[i] = grp;
      if (radar != nullptr && radar[i]) {
        ++n_radar[grp];
        ++in_radar;
      } else {
        ++n_lidar[grp];
        ++in_lidar;
      }
    }
  });
  const int64_t groups = static_cast<int64_t>(group_key.size());
  const int64_t n_voxels = std::min(groups, max_voxels);
  // Groups are numbered in first-hit order. Over the cap, voxels holding radar are kept first, then
  // LiDAR-only ones by first hit; the kept ones keep their first-hit order.
  std::vector<int32_t> voxel_of(groups, -1);
  if (groups > max_voxels && radar != nullptr) {
    int64_t with_radar = 0;
    for (int64_t g = 0; g < groups; ++g) with_radar += n_radar[g] > 0;
    int64_t lidar_only_left = std::max<int64_t>(0, n_voxels - with_radar);
    int64_t radar_left = std::min(with_radar, n_voxels);
    int64_t v = 0;
    for (int64_t g = 0; g < groups; ++g) {
      if (n_radar[g] > 0 ? radar_left-- > 0 : lidar_only_left-- > 0) voxel_of[g] = static_cast<int32_t>(v++);
    }
  } else {
    for (int64_t g = 0; g < n_voxels; ++g) voxel_of[g] = static_cast<int32_t>(g);
  }
  at::Tensor out = at::zeros({n_voxels, max_points, channels}, points.options());
  at::Tensor counts = at::empty({n_voxels}, points.options().dtype(at::kLong));
  at::Tensor coords = at::empty({n_voxels, 3}, points.options().dtype(at::kLong));  // z, y, x
  std::vector<int32_t> radar_kept(groups), lidar_kept(groups), lidar_used(groups, 0), radar_used(groups, 0);
  int64_t* cnt = counts.data_ptr<int64_t>();
  int64_t* crd = coords.data_ptr<int64_t>();
  for (int64_t g = 0; g < groups; ++g) {
    radar_kept[g] = static_cast<int32_t>(std::min<int64_t>(n_radar[g], max_points));
    lidar_kept[g] = static_cast<int32_t>(std::min<int64_t>(n_lidar[g], max_points - radar_kept[g]));
    const int32_t v = voxel_of[g];
    if (v < 0) continue;
    cnt[v] = lidar_kept[g] + radar_kept[g];
    const int64_t key = group_key[g];
    crd[3 * v + 2] = key % w;
    crd[3 * v + 1] = (key / w) % h;
    crd[3 * v + 0] = key / (w * h);
  }
  int64_t kept_lidar = 0, kept_radar = 0;
  const size_t row_bytes = points.element_size() * channels;
  const char* src = static_cast<const char*>(points.data_ptr());
  char* dst = static_cast<char*>(out.data_ptr());
  for (int64_t i = 0; i < n; ++i) {
    const int32_t g = group_of[i];
    if (g < 0 || voxel_of[g] < 0) continue;
    int64_t slot;
    if (radar != nullptr && radar[i]) {
      const int32_t r = radar_used[g]++;
      if (r >= radar_kept[g]) continue;
      slot = lidar_kept[g] + r;
      ++kept_radar;
    } else {
      const int32_t l = lidar_used[g]++;
      if (l >= lidar_kept[g]) continue;
      slot = l;
      ++kept_lidar;
    }
    std::memcpy(dst + (static_cast<int64_t>(voxel_of[g]) * max_points + slot) * row_bytes, src + i * row_bytes, row_bytes);
  }
  at::Tensor dropped = at::tensor({in_lidar - kept_lidar, in_radar - kept_radar, groups - n_voxels}, at::kLong);
  return {out, counts, coords, dropped};
}

TORCH_LIBRARY(lirafusion, m) {
  m.def("subm_rulebook(Tensor coords, int[] spatial_shape, int[] kernel_size, bool check) -> Tensor");
  m.def(
      "strided_rulebook(Tensor coords, int[] spatial_shape, int[] kernel_size, int[] stride, int[] padding, "
      "int[] out_shape, bool check) -> (Tensor, Tensor, Tensor)");
  m.def("sparse_conv(Tensor features, Tensor weight, Tensor table, int identity) -> Tensor");
  m.def("sparse_conv_weight_grad(Tensor features, Tensor grad_out, Tensor table, int identity) -> Tensor");
  m.def(
      "hard_voxelize(Tensor points, float[] voxel_size, float[] point_range, int[] grid, int max_points, "
      "int max_voxels, Tensor? radar) -> (Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(lirafusion, CPU, m) {
  m.impl("subm_rulebook", subm_rulebook);
  m.impl("strided_rulebook", strided_rulebook);
  m.impl("sparse_conv", sparse_conv);
  m.impl("sparse_conv_weight_grad", sparse_conv_weight_grad);
  m.impl("hard_voxelize", hard_voxelize);
}
