// Anchor-sampled cosine-relation loss (Latent 3D-REPA) on CPU tensors and its gradient.
//
//   Y = f / max(|f|, eps) per row (eps = 1e-12), A[g] = Y[g, anchors[g]]  (K rows)
//   S[g] = Y[g] A[g]^T (M x K), for the model (C1 channels) and the teacher (C2 channels)
//   loss = mean_{g,i,a} smooth_l1(S_model - S_teacher, beta)
//
// Gradient with respect to f_model for a unit upstream gradient, with
// P = smooth_l1'(S_model - S_teacher) / (G M K):
//   dY      = P A_model    (the rows' own share)
//   dA      = P^T Y_model  (the anchors' share, added onto rows anchors[g, a])
//   df_row  = (dY_row - <dY_row, Y_row> Y_row) / max(|f_row|, eps)   (|f_row| >= eps)
//   df_row  = dY_row / eps                                          (clamped norm)
//
// One matmul gives the difference of the relations: a block's rows are normalised into
// X = [Y_model | Y_teacher] (rows x (C1 + C2)) and the anchors once into
// B = [A_model | -A_teacher] (K x (C1 + C2)), so X B^T = S_model - S_teacher.
// The gradient is computed in the same pass when asked for (as Liger-Kernel's fused linear
// cross-entropy does): a training step then costs the matmuls X B^T, P A_model and
// P^T Y_model once each, and no tile is recomputed in a backward pass; autograd only scales
// the result by the upstream gradient.
//
// Work split: rows are cut into blocks of kBlockRows, so only kBlockRows x K of the relation
// matrices exists at a time, and each group's blocks into a fixed number of chunks of
// consecutive blocks (chunks_per_group: from G, M and K alone). A task is one chunk: it runs its
// blocks in block order and accumulates its own dA = P^T Y_model partial (K x C1); tasks are
// dealt to the threads by parallel_for, and which thread runs a task changes nothing it
// computes. The loss is the sum of per-block partial sums in block order; an
// anchor's dA is its chunks' partials summed in chunk order (one task per anchor row), pushed
// through the anchor's normalisation and added to its row in anchor order (anchors may
// repeat). Every row's own share is written by the one task that owns its block, and a task's
// matmuls run on its own thread (SerialBlasGuard).
// Determinism: loss and gradient are independent of the thread count (torch.set_num_threads)
// and of the scheduling: bitwise identical for a given shape, dtype and build.
#include "paiworld_cpu.h"

#include <ATen/Config.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/mm.h>
#include <ATen/ops/scalar_tensor.h>

#include <algorithm>
#include <cmath>
#include <vector>

#if AT_MKL_ENABLED() && defined(__GNUC__) && !defined(_WIN32)
// MKL's C entry point (mkl_service.h maps mkl_set_num_threads_local to it), exported by
// libtorch_cpu in MKL builds; weak, so a library without it loads and the pin is skipped.
extern "C" int MKL_Set_Num_Threads_Local(int) __attribute__((weak));
#define PAIWORLD_PIN_MKL 1
#endif

namespace paiworld {
namespace {

// Runs the BLAS calls of one task on its own thread: MKL's result for a given shape changes
// with the threads it may use (it splits a long reduction, e.g. P A_model over K, among them,
// and differs again inside a parallel region), and that number follows torch.set_num_threads.
// Pinned to one thread, a matmul's result depends on its shape alone. OpenBLAS divides only
// the output among its threads (and runs one inside an OpenMP region).
struct SerialBlasGuard {
#ifdef PAIWORLD_PIN_MKL
  int previous = -1;
  SerialBlasGuard() {
    if (&MKL_Set_Num_Threads_Local != nullptr) {
      previous = MKL_Set_Num_Threads_Local(1);
    }
  }
  ~SerialBlasGuard() {
    if (previous >= 0) {
      MKL_Set_Num_Threads_Local(previous);  // 0 restores the global setting
    }
  }
#else
  SerialBlasGuard() = default;
#endif
  SerialBlasGuard(const SerialBlasGuard&) = delete;
  SerialBlasGuard& operator=(const SerialBlasGuard&) = delete;
};

constexpr double kNormEps = 1e-12;
// Rows per block: a block's tiles (normalised rows, relations, dY) stay in a core's L2 for
// channel counts up to ~1k, and M = 4096 still gives 32 blocks to share among threads.
constexpr int64_t kBlockRows = 128;
// Chunks (tasks) aimed for over all groups, where blocks allow: work for that many threads.
constexpr int64_t kMinChunks = 8;

// How many chunks of consecutive blocks each group's nblk blocks are cut into: from the shape
// alone, never the thread count, since the chunks fix the order of dA's sums. At least
// kMinChunks over all groups (where there are blocks enough), more while a chunk keeps at least
// K rows, so the partials (K x C1 per chunk) stay within the size of df (G x M x C1) plus
// kMinChunks K x C1 matrices.
int64_t chunks_per_group(int64_t G, int64_t M, int64_t K, int64_t nblk) {
  const int64_t want = std::max((kMinChunks + G - 1) / std::max<int64_t>(G, 1),
                                M / std::max<int64_t>(K, 1));
  return std::max<int64_t>(1, std::min(nblk, want));
}

// A (G, M, C) feature tensor of any token dtype, read by strides (in elements).
struct Features {
  const void* data;
  at::ScalarType dtype;
  int64_t C, stride_g, stride_m, stride_c;
};

Features features_of(const at::Tensor& f) {
  return {f.data_ptr(), f.scalar_type(), f.size(2), f.stride(0), f.stride(1), f.stride(2)};
}

// The clamped norm of a row as a reciprocal, and whether the norm's own gradient flows
// (|f| >= eps, as clamp_min's backward). A NaN norm gives a NaN scale.
template <typename acc_t>
struct RowNorm {
  acc_t inv;
  bool through;
  explicit RowNorm(acc_t norm)
      : inv(acc_t(1) / (norm < acc_t(kNormEps) ? acc_t(kNormEps) : norm)),
        through(norm >= acc_t(kNormEps)) {}
  RowNorm() : inv(1), through(true) {}
};

// out = sign * src / max(|src|, eps); returns the row's RowNorm.
template <typename src_t, typename acc_t>
RowNorm<acc_t> normalize_row_typed(const src_t* __restrict__ src, int64_t stride_c, int64_t C,
                                   acc_t sign, acc_t* __restrict__ out) {
  acc_t sum_sq = 0;
  if (stride_c == 1) {
#pragma omp simd reduction(+ : sum_sq)
    for (int64_t c = 0; c < C; ++c) {
      const acc_t v = static_cast<acc_t>(src[c]);
      out[c] = v;
      sum_sq += v * v;
    }
  } else {
    for (int64_t c = 0; c < C; ++c) {
      const acc_t v = static_cast<acc_t>(src[c * stride_c]);
      out[c] = v;
      sum_sq += v * v;
    }
  }
  const RowNorm<acc_t> rn(std::sqrt(sum_sq));
  const acc_t scale = sign * rn.inv;
  for (int64_t c = 0; c < C; ++c) {
    out[c] *= scale;
  }
  return rn;
}

template <typename acc_t>
RowNorm<acc_t> normalize_row(const Features& f, int64_t g, int64_t i, acc_t sign, acc_t* out) {
  const int64_t off = g * f.stride_g + i * f.stride_m;
  switch (f.dtype) {
    case at::kFloat:
      return normalize_row_typed(static_cast<const float*>(f.data) + off, f.stride_c, f.C,
                                 sign, out);
    case at::kDouble:
      return normalize_row_typed(static_cast<const double*>(f.data) + off, f.stride_c, f.C,
                                 sign, out);
    case at::kHalf:
      return normalize_row_typed(static_cast<const at::Half*>(f.data) + off, f.stride_c, f.C,
                                 sign, out);
    case at::kBFloat16:
      return normalize_row_typed(static_cast<const at::BFloat16*>(f.data) + off, f.stride_c,
                                 f.C, sign, out);
    default:
      TORCH_CHECK(false, "relation_loss (cpp): unsupported feature dtype ", f.dtype);
  }
}

// df = (dy - <dy, y> y) / max(|f|, eps): the normalisation's backward for one row.
template <typename acc_t>
inline void normalize_backward_row(const acc_t* __restrict__ dy, const acc_t* __restrict__ y,
                                   RowNorm<acc_t> rn, int64_t C, acc_t* __restrict__ df) {
  acc_t dot = 0;
#pragma omp simd reduction(+ : dot)
  for (int64_t c = 0; c < C; ++c) {
    dot += dy[c] * y[c];
  }
  const acc_t proj = rn.through ? dot : acc_t(0);
  for (int64_t c = 0; c < C; ++c) {
    df[c] = (dy[c] - proj * y[c]) * rn.inv;
  }
}

template <typename acc_t>
inline acc_t smooth_l1(acc_t d, acc_t beta) {
  const acc_t ad = std::abs(d);
  return ad < beta ? acc_t(0.5) * ad * ad / beta : ad - acc_t(0.5) * beta;
}

// d/dd smooth_l1: d / beta inside, sign(d) outside (sign(0) = 0 for beta = 0, NaN stays NaN).
template <typename acc_t>
inline acc_t smooth_l1_grad(acc_t d, acc_t beta) {
  const acc_t sign = d > 0 ? acc_t(1) : (d < 0 ? acc_t(-1) : d);
  return std::abs(d) < beta ? d / beta : sign;
}

template <typename acc_t>
struct Problem {
  Features model, teacher;
  int64_t G, M, K, C1, C2;
  acc_t beta;
  at::TensorOptions opts;  // compute dtype on the CPU
};

// The K anchors of every group, normalised once: rows (G, K, C1 + C2) = [A_model | -A_teacher].
template <typename acc_t>
struct AnchorRows {
  at::Tensor rows;
  std::vector<int64_t> index;        // (G * K) row of each anchor
  std::vector<RowNorm<acc_t>> norm;  // (G * K) of the model rows
};

template <typename acc_t>
AnchorRows<acc_t> normalize_anchors(const Problem<acc_t>& p, const at::Tensor& anchors) {
  const int64_t C = p.C1 + p.C2;
  AnchorRows<acc_t> a;
  a.index.resize(p.G * p.K);
  a.norm.resize(p.G * p.K);
  const int64_t* ip = anchors.data_ptr<int64_t>();
  for (int64_t g = 0; g < p.G; ++g) {
    for (int64_t k = 0; k < p.K; ++k) {
      const int64_t r = ip[g * anchors.stride(0) + k * anchors.stride(1)];
      TORCH_CHECK(r >= 0 && r < p.M, "relation_loss (cpp): anchors must lie in [0, M=", p.M,
                  "), got ", r);
      a.index[g * p.K + k] = r;
    }
  }
  a.rows = at::empty({p.G, p.K, C}, p.opts);
  acc_t* ap = a.rows.template data_ptr<acc_t>();
  at::parallel_for(0, p.G * p.K, 16, [&](int64_t begin, int64_t end) {
    for (int64_t t = begin; t < end; ++t) {
      const int64_t g = t / p.K, r = a.index[t];
      a.norm[t] = normalize_row(p.model, g, r, acc_t(1), ap + t * C);
      normalize_row(p.teacher, g, r, acc_t(-1), ap + t * C + p.C1);
    }
  });
  return a;
}

// Per-chunk partial sums of dA = P^T Y_model: grad (G * chunks, K, C1), chunk c of group g
// at row g * chunks + c, covering blocks c * nblk / chunks .. (c + 1) * nblk / chunks - 1.
template <typename acc_t>
struct AnchorGradPartials {
  at::Tensor grad;
  int64_t chunks = 0;
};

// Runs every row block; returns the sum of all smooth_l1 terms. With kGrad it also writes the
// rows' own share of df (G, M, C1) contiguous for every row, with P scaled by grad_scale, and
// fills `partials` with the anchors' share.
template <typename acc_t, bool kGrad>
double run_blocks(const Problem<acc_t>& p, const AnchorRows<acc_t>& anchors, acc_t grad_scale,
                  acc_t* df, AnchorGradPartials<acc_t>* partials) {
  const int64_t T = kBlockRows, K = p.K, C1 = p.C1, C = p.C1 + p.C2;
  const int64_t nblk = (p.M + T - 1) / T;
  const int64_t chunks = chunks_per_group(p.G, p.M, K, nblk);
  std::vector<double> block_loss(p.G * nblk, 0.0);
  if constexpr (kGrad) {
    partials->chunks = chunks;
    partials->grad = at::empty({p.G * chunks, K, C1}, p.opts);
  }

  at::parallel_for(0, p.G * chunks, 1, [&](int64_t task_begin, int64_t task_end) {
    const SerialBlasGuard serial_blas;
    at::Tensor x = at::empty({T, C}, p.opts);  // [Y_model | Y_teacher] of the block's rows
    at::Tensor d = at::empty({T, K}, p.opts);  // S_model - S_teacher, then P
    at::Tensor dy = kGrad ? at::empty({T, C1}, p.opts) : at::Tensor();
    std::vector<RowNorm<acc_t>> rn(T);
    acc_t* xp = x.template data_ptr<acc_t>();
    acc_t* dp = d.template data_ptr<acc_t>();
    for (int64_t task = task_begin; task < task_end; ++task) {
      const int64_t g = task / chunks, c = task % chunks;
      const int64_t b0 = c * nblk / chunks, b1 = (c + 1) * nblk / chunks;
      const at::Tensor b = anchors.rows.select(0, g);
      at::Tensor grad_anchor = kGrad ? partials->grad.select(0, task) : at::Tensor();
      for (int64_t blk = b0; blk < b1; ++blk) {
        const int64_t i0 = blk * T;
        const int64_t rows = std::min(T, p.M - i0);
        for (int64_t r = 0; r < rows; ++r) {
          rn[r] = normalize_row(p.model, g, i0 + r, acc_t(1), xp + r * C);
          normalize_row(p.teacher, g, i0 + r, acc_t(1), xp + r * C + C1);
        }
        const at::Tensor x_v = x.narrow(0, 0, rows);
        at::Tensor d_v = d.narrow(0, 0, rows);
        at::mm_out(d_v, x_v, b.t());
        double block_sum = 0.0;
        for (int64_t r = 0; r < rows; ++r) {
          acc_t row_sum = 0;
          const acc_t* dr = dp + r * K;
#pragma omp simd reduction(+ : row_sum)
          for (int64_t k = 0; k < K; ++k) {
            row_sum += smooth_l1(dr[k], p.beta);
          }
          block_sum += static_cast<double>(row_sum);
        }
        block_loss[g * nblk + blk] = block_sum;
        if constexpr (kGrad) {
          for (int64_t e = 0; e < rows * K; ++e) {  // P overwrites the difference
            dp[e] = smooth_l1_grad(dp[e], p.beta) * grad_scale;
          }
          at::Tensor dy_v = dy.narrow(0, 0, rows);
          at::mm_out(dy_v, d_v, b.narrow(1, 0, C1));
          const acc_t* dyp = dy.template data_ptr<acc_t>();
          for (int64_t r = 0; r < rows; ++r) {
            normalize_backward_row(dyp + r * C1, xp + r * C, rn[r], C1,
                                                 df + (g * p.M + i0 + r) * C1);
          }
          if (blk == b0) {  // the chunk's first block initialises its partial
            at::mm_out(grad_anchor, d_v.t(), x_v.narrow(1, 0, C1));
          } else {
            grad_anchor.addmm_(d_v.t(), x_v.narrow(1, 0, C1));
          }
        }
      }
    }
  });

  double total = 0.0;
  for (double v : block_loss) {
    total += v;
  }
  return total;
}

// The anchors' share of df: each anchor's dA is its group's chunk partials summed in chunk
// order and pushed through the anchor row's normalisation (one task per anchor, the result
// left in the chunk-0 partial); then added to the rows in anchor order (anchors may repeat).
template <typename acc_t>
void add_anchor_share(const Problem<acc_t>& p, const AnchorRows<acc_t>& anchors,
                      const AnchorGradPartials<acc_t>& partials, acc_t* df) {
  const int64_t K = p.K, C1 = p.C1, C = p.C1 + p.C2;
  const int64_t chunks = partials.chunks;
  acc_t* gp = partials.grad.template data_ptr<acc_t>();
  const acc_t* ap = anchors.rows.template data_ptr<acc_t>();
  const int64_t grain = std::max<int64_t>(1, 4096 / std::max<int64_t>(C1 * chunks, 1));
  at::parallel_for(0, p.G * K, grain, [&](int64_t t_begin, int64_t t_end) {
    // 64-byte aligned, as every other buffer the vectorised reductions read.
    at::Tensor sum_buf = at::empty({C1}, p.opts);
    acc_t* sum = sum_buf.template data_ptr<acc_t>();
    for (int64_t t = t_begin; t < t_end; ++t) {
      const int64_t g = t / K, k = t % K;
      acc_t* first = gp + (g * chunks * K + k) * C1;  // chunk 0's row k
      for (int64_t c = 0; c < C1; ++c) {
        sum[c] = first[c];
      }
      for (int64_t ch = 1; ch < chunks; ++ch) {
        const acc_t* row = first + ch * K * C1;
#pragma omp simd
        for (int64_t c = 0; c < C1; ++c) {
          sum[c] += row[c];
        }
      }
      normalize_backward_row(sum, ap + t * C, anchors.norm[t], C1, first);
    }
  });
  at::parallel_for(0, p.G, 1, [&](int64_t g_begin, int64_t g_end) {
    for (int64_t g = g_begin; g < g_end; ++g) {
      for (int64_t k = 0; k < K; ++k) {
        const acc_t* v = gp + (g * chunks * K + k) * C1;
        acc_t* out = df + (g * p.M + anchors.index[g * K + k]) * C1;
#pragma omp simd
        for (int64_t c = 0; c < C1; ++c) {
          out[c] += v[c];
        }
      }
    }
  });
}

void check_inputs(const at::Tensor& f_model, const at::Tensor& f_teacher,
                  const at::Tensor& anchors, double beta) {
  TORCH_CHECK(f_model.dim() == 3 && f_teacher.dim() == 3,
              "relation_loss (cpp): features must be (G, M, C), got ", f_model.sizes(), " and ",
              f_teacher.sizes());
  TORCH_CHECK(f_model.size(0) == f_teacher.size(0) && f_model.size(1) == f_teacher.size(1),
              "relation_loss (cpp): f_teacher must match f_model in (G, M)");
  TORCH_CHECK(anchors.dim() == 2 && anchors.size(0) == f_model.size(0) &&
                  anchors.scalar_type() == at::kLong,
              "relation_loss (cpp): anchors must be (G, K) int64, got ", anchors.sizes(), " ",
              anchors.scalar_type());
  for (const at::Tensor* t : {&f_model, &f_teacher, &anchors}) {
    TORCH_CHECK(t->device().is_cpu(), "relation_loss (cpp): inputs must be CPU tensors");
  }
  TORCH_CHECK(std::isfinite(beta) && beta >= 0, "relation_loss (cpp): beta must be >= 0");
}

template <typename acc_t>
std::tuple<at::Tensor, at::Tensor> relation_loss_impl(const at::Tensor& f_model,
                                                      const at::Tensor& f_teacher,
                                                      const at::Tensor& anchors, double beta,
                                                      bool compute_grad) {
  const Problem<acc_t> p{features_of(f_model), features_of(f_teacher), f_model.size(0),
                         f_model.size(1), anchors.size(1), f_model.size(2), f_teacher.size(2),
                         static_cast<acc_t>(beta),
                         at::TensorOptions().dtype(c10::CppTypeToScalarType<acc_t>::value)};
  const auto a = normalize_anchors(p, anchors);
  const double count = static_cast<double>(p.G) * p.M * p.K;
  if (!compute_grad) {
    const double total = run_blocks<acc_t, false>(p, a, acc_t(0), nullptr, nullptr);
    return {at::scalar_tensor(total / count, p.opts), at::empty({0}, p.opts)};
  }
  at::Tensor df = at::empty({p.G, p.M, p.C1}, p.opts);
  AnchorGradPartials<acc_t> partials;
  const double total = run_blocks<acc_t, true>(p, a, static_cast<acc_t>(1.0 / count),
                                               df.template data_ptr<acc_t>(), &partials);
  add_anchor_share(p, a, partials, df.template data_ptr<acc_t>());
  return {at::scalar_tensor(total / count, p.opts), df};
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> relation_loss(const at::Tensor& f_model,
                                                 const at::Tensor& f_teacher,
                                                 const at::Tensor& anchors, double beta,
                                                 bool compute_grad) {
  check_inputs(f_model, f_teacher, anchors, beta);
  if (f_model.scalar_type() == at::kDouble) {
    return relation_loss_impl<double>(f_model, f_teacher, anchors, beta, compute_grad);
  }
  return relation_loss_impl<float>(f_model, f_teacher, anchors, beta, compute_grad);
}

}  // namespace paiworld
