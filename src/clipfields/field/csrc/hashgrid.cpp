// Instant-NGP multi-resolution hash encoding on the CPU (forward and table gradient), a fused
// Adam update for the table, and a random-gather microkernel (gather_rows) that measures the
// machine's rate of the kernel's memory access pattern for benchmarks.limits.
// Layout: see clipfields/field/hashgrid.py (the PyTorch reference); level l owns the rows
// [offsets[l], offsets[l+1]), line-aligned padding included.
//
// Forward: levels outer, OpenMP over points within a level; each chunk of points first computes
// its 8 corner rows and weights and prefetches the rows, then gathers them.
// Backward: OpenMP over levels. Level l owns table rows [offsets[l], offsets[l+1]), so threads never
// write the same row and no atomics are needed. The gradient goes into a caller-owned buffer that
// is reused across steps: each level first zeroes the rows it touched last time, then scatters, and
// records the rows it touched (a per-level bitmap, 128 KiB for a hashed level of 2^20 rows, so it
// stays in L2; all zero between calls), listed in ascending order for the next pass over them.
//
// Built with -ffp-contract=off so that float arithmetic is rounded like the reference's separate
// torch ops (no fused multiply-add), which makes the float32 results match it closely.

#include <torch/extension.h>

#include <omp.h>
#include <sys/mman.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

constexpr uint32_t P1 = 2654435761u;
constexpr uint32_t P2 = 805459861u;
#ifndef HG_PD
#define HG_PD 8
#endif
constexpr int PD = HG_PD;  // pipeline depth in points (power of 2): corners computed + prefetched ahead
constexpr int64_t PF_ROWS = 16;
constexpr int64_t kParallelMin = 1 << 14;  // point-levels below which threads cost more than they save  // prefetch distance (rows) when walking a row list

struct Level {
  int64_t offset;   // first row of the level
  int64_t size;     // rows owned
  uint32_t res;     // resolution R_l
  uint32_t n1;      // R_l + 1
  bool dense;
  uint32_t hash_mask;  // 2**log2T - 1
};

std::vector<Level> make_levels(const std::vector<int64_t>& offsets, const std::vector<int64_t>& res,
                               const std::vector<bool>& dense, int64_t log2T) {
  TORCH_CHECK(offsets.size() == res.size() + 1 && dense.size() == res.size(),
              "hashgrid: offsets must have levels+1 entries");
  std::vector<Level> out(res.size());
  for (size_t l = 0; l < res.size(); ++l) {
    out[l].offset = offsets[l];
    out[l].size = offsets[l + 1] - offsets[l];
    out[l].res = static_cast<uint32_t>(res[l]);
    out[l].n1 = static_cast<uint32_t>(res[l] + 1);
    out[l].dense = dense[l];
    out[l].hash_mask = static_cast<uint32_t>((int64_t(1) << log2T) - 1);
  }
  return out;
}

// Corner rows (absolute, into the stacked table) and trilinear weights of one point at one level,
// computed exactly as hash_encode_reference does: p = clamp(x,0,1) * R, p0 = min(floor(p), R-1),
// frac = p - p0, w = (wx * wy) * wz; corner c has offsets (c&1, (c>>1)&1, (c>>2)&1).
template <typename T>
inline void corners(const T* xp, const Level& L, int64_t* idx, T* w) {
  const T resf = static_cast<T>(L.res);
  T frac[3];
  uint32_t v[3];
  for (int d = 0; d < 3; ++d) {
    // fmax/fmin map NaN to 0, so a NaN position can never index outside the table.
    T xd = std::fmin(std::fmax(xp[d], T(0)), T(1));
    T p = xd * resf;
    T p0 = std::floor(p);
    if (p0 > resf - T(1)) p0 = resf - T(1);
    frac[d] = p - p0;
    v[d] = static_cast<uint32_t>(p0);
  }
  T wx[2] = {T(1) - frac[0], frac[0]};
  T wy[2] = {T(1) - frac[1], frac[1]};
  T wz[2] = {T(1) - frac[2], frac[2]};
  if (L.dense) {
    const int64_t n1 = L.n1, n2 = int64_t(L.n1) * L.n1;
    for (int c = 0; c < 8; ++c) {
      const int dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
      idx[c] = L.offset + (v[0] + dx) + (v[1] + dy) * n1 + (v[2] + dz) * n2;
      w[c] = (wx[dx] * wy[dy]) * wz[dz];
    }
  } else {
    for (int c = 0; c < 8; ++c) {
      const int dx = c & 1, dy = (c >> 1) & 1, dz = (c >> 2) & 1;
      const uint32_t h = (v[0] + dx) ^ ((v[1] + dy) * P1) ^ ((v[2] + dz) * P2);
      idx[c] = L.offset + (h & L.hash_mask);
      w[c] = (wx[dx] * wy[dy]) * wz[dz];
    }
  }
}

// Software pipeline over the points [b, e) of one level: the corners of point i + PD are computed
// and their rows prefetched while point i is processed (ring of PD slots).
template <typename T, typename Prefetch, typename Body>
inline void pipelined(const T* x, const Level& lv, int64_t b, int64_t e, Prefetch&& prefetch,
                      Body&& body) {
  int64_t idx[PD][8];
  T w[PD][8];
  const int64_t head = std::min<int64_t>(e, b + PD);
  for (int64_t i = b; i < head; ++i) {
    const int s = static_cast<int>((i - b) & (PD - 1));
    corners<T>(x + i * 3, lv, idx[s], w[s]);
    prefetch(idx[s]);
  }
  for (int64_t i = b; i < e; ++i) {
    const int s = static_cast<int>((i - b) & (PD - 1));
    body(i, idx[s], w[s]);
    const int64_t j = i + PD;
    if (j < e) {
      corners<T>(x + j * 3, lv, idx[s], w[s]);
      prefetch(idx[s]);
    }
  }
}

// F > 0: compile-time feature count; F == 0: runtime count `nf`.
template <typename T, int F>
void forward_impl(const T* x, const T* table, T* out, int64_t N, int nf,
                  const std::vector<Level>& levels) {
  const int nfeat = F > 0 ? F : nf;
  const int64_t L = static_cast<int64_t>(levels.size());
  const int64_t stride = L * nfeat;
#pragma omp parallel if (N * L >= kParallelMin)
  {
    const int t = omp_get_thread_num(), nt = omp_get_num_threads();
    const int64_t b = N * t / nt, e = N * (t + 1) / nt;
    for (int64_t l = 0; l < L; ++l) {  // no barrier: levels write disjoint output columns
      auto prefetch = [&](const int64_t* id) {
        for (int c = 0; c < 8; ++c) __builtin_prefetch(table + id[c] * nfeat, 0, 1);
      };
      auto body = [&](int64_t n, const int64_t* id, const T* wt) {
        T* o = out + n * stride + l * nfeat;
        if constexpr (F > 0) {
          T acc[F];
          const T* r0 = table + id[0] * F;
          for (int f = 0; f < F; ++f) acc[f] = r0[f] * wt[0];
          for (int c = 1; c < 8; ++c) {
            const T* r = table + id[c] * F;
            const T wc = wt[c];
            for (int f = 0; f < F; ++f) acc[f] += r[f] * wc;
          }
          for (int f = 0; f < F; ++f) o[f] = acc[f];
        } else {
          for (int f = 0; f < nfeat; ++f) {
            T a = table[id[0] * nfeat + f] * wt[0];
            for (int c = 1; c < 8; ++c) a += table[id[c] * nfeat + f] * wt[c];
            o[f] = a;
          }
        }
      };
      pipelined<T>(x, levels[l], b, e, prefetch, body);
    }
  }
}

// Words of the touched-row bitmap: level l owns words [wbase(l), wbase(l+1)), bit i of its word
// k is its row offset + 64 k + i. Per-level words: no two threads ever share a word.
inline int64_t level_words(const Level& lv) { return (lv.size + 63) / 64; }

// mode 0 (reset): zero the rows listed in prev_rows, then scatter; the touched list is the new rows.
// mode 1 (accumulate): scatter on top of the buffer; the touched list is prev rows + new rows.
// bits: the bitmap (all zero on entry and on return). touched[l]: level l's rows, ascending.
template <typename T, int F>
void backward_impl(const T* x, const T* gout, T* grad, uint64_t* bits, int64_t N, int nf,
                   const std::vector<Level>& levels, const int64_t* prev_rows,
                   const int64_t* prev_starts, bool have_prev, int mode,
                   std::vector<std::vector<int64_t>>& touched) {
  const int nfeat = F > 0 ? F : nf;
  const int64_t L = static_cast<int64_t>(levels.size());
  const int64_t stride = L * nfeat;
  std::vector<int64_t> wbase(L + 1, 0);
  for (int64_t l = 0; l < L; ++l) wbase[l + 1] = wbase[l] + level_words(levels[l]);
  touched.assign(L, {});
#pragma omp parallel for schedule(dynamic, 1) if (N * L >= kParallelMin)
  for (int64_t l = 0; l < L; ++l) {
    const Level& lv = levels[l];
    uint64_t* lb = bits + wbase[l];
    const int64_t off = lv.offset;
    if (have_prev) {
      const int64_t b = prev_starts[l], e = prev_starts[l + 1];
      if (mode == 0) {
        for (int64_t k = b; k < e; ++k) {
          if (k + PF_ROWS < e) __builtin_prefetch(grad + prev_rows[k + PF_ROWS] * nfeat, 1, 1);
          T* r = grad + prev_rows[k] * nfeat;
          for (int f = 0; f < nfeat; ++f) r[f] = T(0);
        }
      } else {
        for (int64_t k = b; k < e; ++k) {
          const int64_t i = prev_rows[k] - off;
          lb[i >> 6] |= uint64_t(1) << (i & 63);
        }
      }
    }
    auto prefetch = [&](const int64_t* id) {
      for (int c = 0; c < 8; ++c) __builtin_prefetch(grad + id[c] * nfeat, 1, 1);
    };
    auto body = [&](int64_t n, const int64_t* id, const T* wt) {
      const T* g = gout + n * stride + l * nfeat;
      for (int c = 0; c < 8; ++c) {
        const T wc = wt[c];
        if (wc == T(0)) continue;  // contributes exactly 0: neither scattered nor "touched"
        const int64_t row = id[c];
        T* r = grad + row * nfeat;
        if constexpr (F > 0) {
          for (int f = 0; f < F; ++f) r[f] += g[f] * wc;
        } else {
          for (int f = 0; f < nfeat; ++f) r[f] += g[f] * wc;
        }
        const int64_t i = row - off;
        lb[i >> 6] |= uint64_t(1) << (i & 63);
      }
    };
    pipelined<T>(x, lv, 0, N, prefetch, body);
    // bitmap -> ascending row list; clear the bitmap on the way (all-zero invariant)
    const int64_t nw = level_words(lv);
    int64_t count = 0;
    for (int64_t k = 0; k < nw; ++k) count += __builtin_popcountll(lb[k]);
    std::vector<int64_t>& list = touched[l];
    list.resize(count);
    int64_t j = 0;
    for (int64_t k = 0; k < nw; ++k) {
      uint64_t w = lb[k];
      if (!w) continue;
      lb[k] = 0;
      while (w) {
        list[j++] = off + k * 64 + __builtin_ctzll(w);
        w &= w - 1;
      }
    }
  }
}

std::vector<Level> levels_from(const std::vector<int64_t>& offsets, const std::vector<int64_t>& res,
                               const std::vector<bool>& dense, int64_t log2T) {
  return make_levels(offsets, res, dense, log2T);
}

void check_inputs(const torch::Tensor& x, const torch::Tensor& table, int64_t rows) {
  TORCH_CHECK(x.device().is_cpu() && table.device().is_cpu(), "hashgrid cpp: CPU tensors only");
  TORCH_CHECK(x.dim() == 2 && x.size(1) == 3, "hashgrid cpp: x must be [N,3]");
  TORCH_CHECK(table.dim() == 2 && table.size(0) == rows, "hashgrid cpp: table must be [rows,F]");
  TORCH_CHECK(x.scalar_type() == table.scalar_type(), "hashgrid cpp: x and table dtypes differ");
  TORCH_CHECK(x.is_contiguous() && table.is_contiguous(), "hashgrid cpp: contiguous tensors only");
}

#define DISPATCH_F(nf, ...)                     \
  switch (nf) {                                 \
    case 1: { constexpr int FF = 1; __VA_ARGS__; break; } \
    case 2: { constexpr int FF = 2; __VA_ARGS__; break; } \
    case 4: { constexpr int FF = 4; __VA_ARGS__; break; } \
    case 8: { constexpr int FF = 8; __VA_ARGS__; break; } \
    case 16: { constexpr int FF = 16; __VA_ARGS__; break; } \
    default: { TORCH_CHECK(nf <= 64, "hashgrid cpp: at most 64 features"); \
               constexpr int FF = 0; __VA_ARGS__; break; } \
  }

torch::Tensor forward(torch::Tensor x, torch::Tensor table, std::vector<int64_t> offsets,
                      std::vector<int64_t> res, std::vector<bool> dense, int64_t log2T) {
  check_inputs(x, table, offsets.back());
  auto levels = levels_from(offsets, res, dense, log2T);
  const int64_t N = x.size(0);
  const int nf = static_cast<int>(table.size(1));
  auto out = torch::empty({N, static_cast<int64_t>(levels.size()) * nf}, table.options());
  AT_DISPATCH_FLOATING_TYPES(table.scalar_type(), "hashgrid_forward", [&] {
    DISPATCH_F(nf, forward_impl<scalar_t, FF>(x.data_ptr<scalar_t>(), table.data_ptr<scalar_t>(),
                                              out.data_ptr<scalar_t>(), N, nf, levels));
  });
  return out;
}

// Scatters the table gradient of `grad_out [N, L*F]` into `grad [rows, F]` (see mode above).
// `mask` is the touched-row bitmap, int64 [sum over levels of ceil(rows_l / 64)], all zero (it is
// again on return). Returns (rows, starts): the touched rows, level by level (level l's are
// rows[starts[l]:starts[l+1]], ascending), each listed once.
std::vector<torch::Tensor> backward(torch::Tensor x, torch::Tensor grad_out, torch::Tensor grad,
                                    torch::Tensor mask, torch::Tensor prev_rows,
                                    torch::Tensor prev_starts, int64_t mode,
                                    std::vector<int64_t> offsets, std::vector<int64_t> res,
                                    std::vector<bool> dense, int64_t log2T) {
  check_inputs(x, grad, offsets.back());
  auto levels = levels_from(offsets, res, dense, log2T);
  const int64_t N = x.size(0);
  const int64_t L = static_cast<int64_t>(levels.size());
  const int nf = static_cast<int>(grad.size(1));
  TORCH_CHECK(grad_out.is_contiguous() && grad_out.scalar_type() == grad.scalar_type() &&
                  grad_out.size(0) == N && grad_out.size(1) == L * nf,
              "hashgrid cpp: grad_out must be contiguous [N, L*F] of the table dtype");
  int64_t words = 0;
  for (const auto& lv : levels) words += level_words(lv);
  TORCH_CHECK(mask.scalar_type() == torch::kInt64 && mask.numel() == words && mask.is_contiguous(),
              "hashgrid cpp: mask must be the int64 bitmap of ", words, " words");
  const bool have_prev = prev_starts.numel() == L + 1;
  if (have_prev) {
    TORCH_CHECK(prev_rows.scalar_type() == torch::kInt64 && prev_starts.scalar_type() == torch::kInt64 &&
                    prev_rows.is_contiguous() && prev_starts.is_contiguous(),
                "hashgrid cpp: prev rows/starts must be contiguous int64");
  }
  std::vector<std::vector<int64_t>> touched;
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "hashgrid_backward", [&] {
    DISPATCH_F(nf, backward_impl<scalar_t, FF>(
                       x.data_ptr<scalar_t>(), grad_out.data_ptr<scalar_t>(),
                       grad.data_ptr<scalar_t>(), reinterpret_cast<uint64_t*>(mask.data_ptr<int64_t>()), N, nf, levels,
                       have_prev ? prev_rows.data_ptr<int64_t>() : nullptr,
                       have_prev ? prev_starts.data_ptr<int64_t>() : nullptr, have_prev,
                       static_cast<int>(mode), touched));
  });
  auto starts = torch::empty({L + 1}, torch::kInt64);
  auto* s = starts.data_ptr<int64_t>();
  s[0] = 0;
  for (int64_t l = 0; l < L; ++l) s[l + 1] = s[l] + static_cast<int64_t>(touched[l].size());
  auto rows = torch::empty({s[L]}, torch::kInt64);
  auto* r = rows.data_ptr<int64_t>();
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t l = 0; l < L; ++l) std::copy(touched[l].begin(), touched[l].end(), r + s[l]);
  return {rows, starts};
}

template <typename T>
void zero_rows_impl(T* g, const int64_t* r, int64_t K, int64_t F) {
#pragma omp parallel for schedule(static)
  for (int64_t k = 0; k < K; ++k) {
    if (k + PF_ROWS < K) __builtin_prefetch(g + r[k + PF_ROWS] * F, 1, 1);
    T* row = g + r[k] * F;
    for (int64_t f = 0; f < F; ++f) row[f] = T(0);
  }
}

// Zero the listed rows of `grad [rows, F]`.
void zero_rows(torch::Tensor grad, torch::Tensor rows) {
  TORCH_CHECK(grad.is_contiguous() && rows.is_contiguous() && rows.scalar_type() == torch::kInt64,
              "zero_rows: contiguous grad and int64 rows");
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "zero_rows", [&] {
    zero_rows_impl<scalar_t>(grad.data_ptr<scalar_t>(), rows.data_ptr<int64_t>(), rows.numel(),
                             grad.size(1));
  });
}

// ---------------------------------------------------------------------------------------------
// Adam, element by element in the same order of operations as torch.optim.Adam
// (_single_tensor_adam, weight_decay as L2 added to the gradient):
//   g = grad + wd * p;  m = lerp(m, g, 1 - b1);  v = v * b2 + (1 - b2) * g * g;
//   p = p + (-lr / bc1) * m / (sqrt(v) / sqrt(bc2) + eps)
template <typename T>
inline void adam_elem(T& p, T gr, T& m, T& v, T wd, T w1, T b2, T omb2, T neg_step, T bc2s, T eps) {
  T g = gr + wd * p;
  m = (w1 < T(0.5)) ? m + w1 * (g - m) : g - (g - m) * (T(1) - w1);
  v = v * b2;
  v = v + omb2 * g * g;
  T denom = std::sqrt(v) / bc2s + eps;
  p = p + neg_step * m / denom;
}

struct AdamArgs {
  double lr, beta1, beta2, eps, wd;
  int64_t step;
};

// consume: write 0 into the gradient after reading it (saves the separate zeroing pass over the
// same random rows that the next backward would otherwise do).
// p, g: rows of F contiguous elements; m, v: rows of F elements `ms` apart (ms = F for separate
// arrays; ms = 2F when m and v of a row are interleaved in one [R, 2, F] array, so that both
// moments of a row share one 64-byte cache line for F = 8 float32: one random access fewer).
template <typename T>
void adam_kernel(T* p, T* g, T* m, T* v, int64_t ms, int64_t n_rows, int64_t F,
                 const int64_t* rows, const AdamArgs& a, bool consume) {
  const double bc1 = 1.0 - std::pow(a.beta1, static_cast<double>(a.step));
  const double bc2 = 1.0 - std::pow(a.beta2, static_cast<double>(a.step));
  const T neg_step = static_cast<T>(-(a.lr / bc1));
  const T bc2s = static_cast<T>(std::pow(bc2, 0.5));  // as Python's bc2**0.5 in torch.optim.Adam
  const T wd = static_cast<T>(a.wd), w1 = static_cast<T>(1.0 - a.beta1);
  const T b2 = static_cast<T>(a.beta2), omb2 = static_cast<T>(1.0 - a.beta2);
  const T eps = static_cast<T>(a.eps);
  auto do_row = [&](int64_t r) {
    T* pr = p + r * F;
    T* gr = g + r * F;
    T* mr = m + r * ms;
    T* vr = v + r * ms;
#pragma omp simd
    for (int64_t f = 0; f < F; ++f) {
      adam_elem<T>(pr[f], gr[f], mr[f], vr[f], wd, w1, b2, omb2, neg_step, bc2s, eps);
      if (consume) gr[f] = T(0);
    }
  };
  if (rows == nullptr) {
#pragma omp parallel for schedule(static)
    for (int64_t r = 0; r < n_rows; ++r) do_row(r);
  } else {
#pragma omp parallel for schedule(static)
    for (int64_t k = 0; k < n_rows; ++k) {
      if (k + 8 < n_rows) {
        const int64_t pr = rows[k + 8];
        __builtin_prefetch(p + pr * F, 1, 1);
        __builtin_prefetch(g + pr * F, 1, 1);
        __builtin_prefetch(m + pr * ms, 1, 1);
        if (ms != 2 * F || F * sizeof(T) * 2 > 64) __builtin_prefetch(v + pr * ms, 1, 1);
      }
      do_row(rows[k]);
    }
  }
}

// In-place Adam step on param/grad [R, F] (contiguous) and exp_avg/exp_avg_sq [R, F] (rows may be
// strided, e.g. views into one interleaved [R, 2, F] array; unit stride within a row): every row
// when `dense`, else only the listed rows (each at most once; rows[k] < R is checked by the
// caller). With `consume` the gradient entries read are set to 0.
void adam_step(torch::Tensor param, torch::Tensor grad, torch::Tensor exp_avg,
               torch::Tensor exp_avg_sq, torch::Tensor rows, bool dense, double lr, double beta1,
               double beta2, double eps, double weight_decay, int64_t step, bool consume) {
  for (auto* t : {&param, &grad, &exp_avg, &exp_avg_sq}) {
    TORCH_CHECK(t->device().is_cpu() && t->dim() == 2 && t->sizes() == param.sizes() &&
                    t->scalar_type() == param.scalar_type() && t->stride(1) == 1,
                "adam_step: CPU [R,F] tensors of one dtype with unit inner stride");
  }
  TORCH_CHECK(param.is_contiguous() && grad.is_contiguous(), "adam_step: contiguous param, grad");
  TORCH_CHECK(exp_avg.stride(0) == exp_avg_sq.stride(0) && exp_avg.stride(0) >= param.size(1),
              "adam_step: both moments need the same row stride");
  TORCH_CHECK(dense || (rows.scalar_type() == torch::kInt64 && rows.is_contiguous()),
              "adam_step: rows must be contiguous int64");
  AdamArgs a{lr, beta1, beta2, eps, weight_decay, step};
  AT_DISPATCH_FLOATING_TYPES(param.scalar_type(), "adam_step", [&] {
    adam_kernel<scalar_t>(param.data_ptr<scalar_t>(), grad.data_ptr<scalar_t>(),
                          exp_avg.data_ptr<scalar_t>(), exp_avg_sq.data_ptr<scalar_t>(),
                          exp_avg.stride(0), dense ? param.size(0) : rows.numel(),
                          param.size(1), dense ? nullptr : rows.data_ptr<int64_t>(), a, consume);
  });
}

template <typename T>
void nonzero_rows_impl(const T* g, int64_t R, int64_t F, std::vector<std::vector<int64_t>>& parts) {
#pragma omp parallel
  {
    const int t = omp_get_thread_num(), nt = omp_get_num_threads();
#pragma omp single
    parts.assign(nt, {});
    const int64_t b = R * t / nt, e = R * (t + 1) / nt;
    std::vector<int64_t> out;
    for (int64_t r = b; r < e; ++r) {
      bool nz = false;
      for (int64_t f = 0; f < F; ++f) nz |= (g[r * F + f] != T(0));
      if (nz) out.push_back(r);
    }
    parts[t] = std::move(out);
  }
}

// Rows of `grad [R,F]` with any non-zero entry, ascending (int64).
torch::Tensor nonzero_rows(torch::Tensor grad) {
  TORCH_CHECK(grad.is_contiguous() && grad.dim() == 2, "nonzero_rows: contiguous [R,F]");
  std::vector<std::vector<int64_t>> parts;
  AT_DISPATCH_FLOATING_TYPES(grad.scalar_type(), "nonzero_rows", [&] {
    nonzero_rows_impl<scalar_t>(grad.data_ptr<scalar_t>(), grad.size(0), grad.size(1), parts);
  });
  int64_t total = 0;
  for (auto& p : parts) total += static_cast<int64_t>(p.size());
  auto rows = torch::empty({total}, torch::kInt64);
  int64_t* o = rows.data_ptr<int64_t>();
  for (auto& p : parts) o = std::copy(p.begin(), p.end(), o);
  return rows;
}

// ---------------------------------------------------------------------------------------------
// Random-gather microkernel: the machine's rate of fetching rows of a [R, F] float32 table at
// random indices, with the same OpenMP threads and the same kind of software prefetch as the hash
// grid kernel (which runs PD points x 8 corners = 64 rows ahead). Each thread walks its contiguous
// share of `idx`, prefetches row idx[k + D] and adds row idx[k] into double accumulators, so the
// loads cannot be optimized away. Indices are checked on the way (an out-of-range index is neither
// prefetched nor read) and reported after the loop.
template <int F>
void gather_rows_impl(const float* table, const int64_t* idx, int64_t M, int64_t R, int nf,
                      int64_t D, double* out, int64_t* first_bad) {
  const int nfeat = F > 0 ? F : nf;
  std::vector<std::vector<double>> partial;
  int64_t bad_at = -1;
#pragma omp parallel
  {
    const int t = omp_get_thread_num(), nt = omp_get_num_threads();
#pragma omp single
    partial.assign(nt, std::vector<double>(nfeat, 0.0));
    const int64_t b = M * t / nt, e = M * (t + 1) / nt;
    double acc[64] = {0.0};
    int64_t bad = -1;
    for (int64_t k = b; k < e; ++k) {
      if (k + D < e) {
        const int64_t p = idx[k + D];
        if (static_cast<uint64_t>(p) < static_cast<uint64_t>(R))
          __builtin_prefetch(table + p * nfeat, 0, 1);
      }
      const int64_t i = idx[k];
      if (static_cast<uint64_t>(i) >= static_cast<uint64_t>(R)) {
        if (bad < 0) bad = k;
        continue;
      }
      const float* r = table + i * nfeat;
      if constexpr (F > 0) {
        for (int f = 0; f < F; ++f) acc[f] += static_cast<double>(r[f]);
      } else {
        for (int f = 0; f < nfeat; ++f) acc[f] += static_cast<double>(r[f]);
      }
    }
    for (int f = 0; f < nfeat; ++f) partial[t][f] = acc[f];
    if (bad >= 0) {
#pragma omp critical
      if (bad_at < 0 || bad < bad_at) bad_at = bad;
    }
  }
  for (int f = 0; f < nfeat; ++f) out[f] = 0.0;
  for (const auto& p : partial)
    for (int f = 0; f < nfeat; ++f) out[f] += p[f];
  *first_bad = bad_at;
}

// Sum of the rows table[idx[k]] over k, as float64 [F] (a pure random-gather benchmark; see
// gather_rows_impl). table: contiguous [R, F] float32 (F <= 64); idx: contiguous [M] int64, every
// entry in [0, R); prefetch_distance: how many indices ahead rows are prefetched (0: none).
torch::Tensor gather_rows(torch::Tensor table, torch::Tensor idx, int64_t prefetch_distance) {
  TORCH_CHECK(table.device().is_cpu() && idx.device().is_cpu(), "gather_rows: CPU tensors only");
  TORCH_CHECK(table.scalar_type() == torch::kFloat32,
              "gather_rows: table must be float32, got ", table.scalar_type());
  TORCH_CHECK(table.dim() == 2 && table.is_contiguous(),
              "gather_rows: table must be a contiguous [rows, F] tensor, got shape ",
              table.sizes());
  TORCH_CHECK(table.size(1) >= 1 && table.size(1) <= 64,
              "gather_rows: 1 to 64 features per row, got ", table.size(1));
  TORCH_CHECK(idx.scalar_type() == torch::kInt64,
              "gather_rows: indices must be int64, got ", idx.scalar_type());
  TORCH_CHECK(idx.dim() == 1 && idx.is_contiguous(),
              "gather_rows: indices must be a contiguous 1-D tensor, got shape ", idx.sizes());
  TORCH_CHECK(prefetch_distance >= 0, "gather_rows: prefetch_distance must be >= 0");
  const int64_t R = table.size(0), M = idx.numel();
  const int nf = static_cast<int>(table.size(1));
  auto out = torch::zeros({table.size(1)}, torch::kFloat64);
  int64_t bad = -1;
  const float* tp = table.data_ptr<float>();
  const int64_t* ip = idx.data_ptr<int64_t>();
  double* op = out.data_ptr<double>();
  DISPATCH_F(nf, gather_rows_impl<FF>(tp, ip, M, R, nf, prefetch_distance, op, &bad));
  TORCH_CHECK(bad < 0, "gather_rows: index ", bad < 0 ? 0 : ip[bad], " at position ", bad,
              " is out of range for a table of ", R, " rows");
  return out;
}

// Ask the kernel to back the 2 MiB-aligned interior of `t`'s memory with transparent huge pages
// (madvise(MADV_HUGEPAGE)). Random row access over a 490 MiB table otherwise misses the TLB on
// nearly every access. Takes effect for pages not yet touched (later ones are collapsed by
// khugepaged in the background). Returns false when the call is refused or not available.
bool advise_hugepages(torch::Tensor t) {
#ifdef MADV_HUGEPAGE
  const uintptr_t kHuge = uintptr_t(2) << 20;
  const uintptr_t b = reinterpret_cast<uintptr_t>(t.data_ptr());
  const uintptr_t e = b + static_cast<uintptr_t>(t.numel()) * t.element_size();
  const uintptr_t ab = (b + kHuge - 1) & ~(kHuge - 1), ae = e & ~(kHuge - 1);
  if (ae <= ab) return false;
  return madvise(reinterpret_cast<void*>(ab), ae - ab, MADV_HUGEPAGE) == 0;
#else
  return false;
#endif
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "hash encoding forward: (x [N,3], table [R,F], ...) -> [N, L*F]");
  m.def("backward", &backward, "table gradient into a reused buffer; returns (rows, starts)");
  m.def("zero_rows", &zero_rows, "zero listed rows of a [R,F] tensor");
  m.def("adam_step", &adam_step, "fused Adam step, dense or on listed rows");
  m.def("advise_hugepages", &advise_hugepages, "madvise(MADV_HUGEPAGE) a tensor's memory");
  m.def("nonzero_rows", &nonzero_rows, "rows with a non-zero entry");
  m.def("gather_rows", &gather_rows, "random-gather benchmark: sum of table[idx] rows as float64 [F]",
        py::arg("table"), py::arg("idx"), py::arg("prefetch_distance") = 64);
}
