// Per-head RMSNorm followed by rotary embedding of q and k on CPU tensors, forward and
// backward, from precomputed angles (the Python wrapper builds Geo-RoPE's angles from the
// geometry).
//
// Per token and head of x (q or k), weight w (D,), pair p of channels (c1(p), c2(p)) turning
// by angles[b, s, p]:
//   r = 1 / sqrt(mean(x^2) + eps),  n = w x r,  (y1, y2) = (n1 cos - n2 sin, n1 sin + n2 cos)
// Backward with g = dL/dy: dn = R(-angle) g, u = w dn,
//   dx = r u - r^3 x (u . x) / D,   dw = sum over tokens and heads of dn x r.
//
// Pair layouts (layout argument): 0 interleaved (2p, 2p + 1); 1 rotate-half (p, p + D/2);
// 2 Geo-RoPE's rotate-half within each half: (j, j + D/4) in the ray half, then the same in
// the pose half.
//
// Work split: tasks of kTokenBlock consecutive tokens; a token's cos/sin serve every head of
// q and k. The weight gradients are summed per block (in token order) and then over the
// blocks in order, so they do not depend on the thread count.
#include "paiworld_cpu.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace paiworld {
namespace {

constexpr int64_t kTokenBlock = 16;

// Channels (c1, c2) of each of the D/2 pairs in the given layout.
void pair_channels(int64_t D, int64_t layout, std::vector<int64_t>& c1,
                   std::vector<int64_t>& c2) {
  const int64_t P = D / 2, n = D / 4;
  c1.resize(P);
  c2.resize(P);
  for (int64_t p = 0; p < P; ++p) {
    if (layout == 0) {
      c1[p] = 2 * p;
      c2[p] = 2 * p + 1;
    } else if (layout == 1) {
      c1[p] = p;
      c2[p] = p + P;
    } else {
      c1[p] = p < n ? p : p + n;
      c2[p] = c1[p] + n;
    }
  }
}

// A token tensor read by strides (and, in the backward, its gradient), written contiguously.
template <typename scalar_t>
struct Heads {
  const scalar_t* x;
  const scalar_t* g;  // backward only
  scalar_t* out;
  int64_t H, sb, ss, sh, sd, gb, gs, gh, gd;
};

template <typename scalar_t>
Heads<scalar_t> heads_of(const at::Tensor& x, const at::Tensor* g, at::Tensor& out) {
  Heads<scalar_t> h{x.data_ptr<scalar_t>(), g ? g->data_ptr<scalar_t>() : nullptr,
                    out.data_ptr<scalar_t>(), x.size(2), x.stride(0), x.stride(1),
                    x.stride(2), x.stride(3), 0, 0, 0, 0};
  if (g) {
    h.gb = g->stride(0), h.gs = g->stride(1), h.gh = g->stride(2), h.gd = g->stride(3);
  }
  return h;
}

template <typename scalar_t, typename acc_t>
void run(const std::vector<Heads<scalar_t>>& tensors, const std::vector<const acc_t*>& weights,
         const std::vector<acc_t*>& dw_blocks, const at::Tensor& angles, int64_t B, int64_t S,
         int64_t D, int64_t layout, acc_t eps, bool backward) {
  std::vector<int64_t> c1, c2;
  pair_channels(D, layout, c1, c2);
  const int64_t P = D / 2;
  const acc_t* ap = angles.data_ptr<acc_t>();
  const int64_t asb = angles.size(0) == 1 ? 0 : angles.stride(0);
  const int64_t ass = angles.stride(1), asp = angles.stride(2);
  const int64_t n_blocks = (B * S + kTokenBlock - 1) / kTokenBlock;
  at::parallel_for(0, n_blocks, 1, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> cs(P), sn(P), x1(P), x2(P), d1(P), d2(P);
    for (int64_t blk = begin; blk < end; ++blk) {
      for (int64_t t = blk * kTokenBlock; t < std::min(B * S, (blk + 1) * kTokenBlock); ++t) {
        const int64_t b = t / S, s = t % S;
        for (int64_t p = 0; p < P; ++p) {
          const acc_t a = ap[b * asb + s * ass + p * asp];
          cs[p] = std::cos(a);
          sn[p] = std::sin(a);
        }
        for (size_t i = 0; i < tensors.size(); ++i) {
          const auto& T = tensors[i];
          const acc_t* w = weights[i];
          for (int64_t h = 0; h < T.H; ++h) {
            const scalar_t* x = T.x + b * T.sb + s * T.ss + h * T.sh;
            scalar_t* y = T.out + (t * T.H + h) * D;
            acc_t ss_sum = 0;
            for (int64_t p = 0; p < P; ++p) {
              x1[p] = static_cast<acc_t>(x[c1[p] * T.sd]);
              x2[p] = static_cast<acc_t>(x[c2[p] * T.sd]);
              ss_sum += x1[p] * x1[p] + x2[p] * x2[p];
            }
            const acc_t r = acc_t(1) / std::sqrt(ss_sum / D + eps);
            if (!backward) {
              for (int64_t p = 0; p < P; ++p) {
                const acc_t n1 = x1[p] * r * w[c1[p]], n2 = x2[p] * r * w[c2[p]];
                y[c1[p]] = static_cast<scalar_t>(n1 * cs[p] - n2 * sn[p]);
                y[c2[p]] = static_cast<scalar_t>(n1 * sn[p] + n2 * cs[p]);
              }
              continue;
            }
            const scalar_t* g = T.g + b * T.gb + s * T.gs + h * T.gh;
            acc_t ux = 0;
            for (int64_t p = 0; p < P; ++p) {  // dn = R(-angle) g, then u . x
              const acc_t g1 = static_cast<acc_t>(g[c1[p] * T.gd]);
              const acc_t g2 = static_cast<acc_t>(g[c2[p] * T.gd]);
              d1[p] = g1 * cs[p] + g2 * sn[p];
              d2[p] = g2 * cs[p] - g1 * sn[p];
              ux += d1[p] * w[c1[p]] * x1[p] + d2[p] * w[c2[p]] * x2[p];
            }
            ux /= D;
            acc_t* dw = dw_blocks[i] + blk * D;
            const acc_t r3 = r * r * r;
            for (int64_t p = 0; p < P; ++p) {
              y[c1[p]] = static_cast<scalar_t>(r * d1[p] * w[c1[p]] - r3 * x1[p] * ux);
              y[c2[p]] = static_cast<scalar_t>(r * d2[p] * w[c2[p]] - r3 * x2[p] * ux);
              dw[c1[p]] += d1[p] * x1[p] * r;
              dw[c2[p]] += d2[p] * x2[p] * r;
            }
          }
        }
      }
    }
  });
}

void check(const at::Tensor& q, const at::Tensor& k, const at::Tensor& q_weight,
           const at::Tensor& k_weight, const at::Tensor& angles, int64_t layout) {
  TORCH_CHECK(q.device().is_cpu() && k.device().is_cpu(),
              "qk_norm_rope (cpp): q and k must be CPU tensors");
  TORCH_CHECK(q.dim() == 4 && k.dim() == 4, "qk_norm_rope (cpp): q, k must be (B, S, H, D)");
  const int64_t B = q.size(0), S = q.size(1), D = q.size(3);
  TORCH_CHECK(k.size(0) == B && k.size(1) == S && k.size(3) == D &&
                  k.scalar_type() == q.scalar_type(),
              "qk_norm_rope (cpp): k must be (B, S, H_k, D) of q's dtype");
  TORCH_CHECK(D % 2 == 0 && (layout != 2 || D % 4 == 0) && layout >= 0 && layout <= 2,
              "qk_norm_rope (cpp): head dim ", D, " does not fit layout ", layout);
  TORCH_CHECK(q_weight.numel() == D && k_weight.numel() == D,
              "qk_norm_rope (cpp): weights must be (D,)");
  TORCH_CHECK(angles.dim() == 3 && (angles.size(0) == B || angles.size(0) == 1) &&
                  angles.size(1) == S && angles.size(2) == D / 2,
              "qk_norm_rope (cpp): angles must be (B or 1, S, D/2), got ", angles.sizes());
}

std::vector<at::Tensor> qk_norm_rope_impl(const at::Tensor* grad_q, const at::Tensor* grad_k,
                                          const at::Tensor& q, const at::Tensor& k,
                                          const at::Tensor& q_weight,
                                          const at::Tensor& k_weight, double eps,
                                          const at::Tensor& angles, int64_t layout) {
  check(q, k, q_weight, k_weight, angles, layout);
  const bool backward = grad_q != nullptr;
  TORCH_CHECK(!backward || (grad_q->sizes() == q.sizes() && grad_k->sizes() == k.sizes() &&
                            grad_q->scalar_type() == q.scalar_type() &&
                            grad_k->scalar_type() == q.scalar_type()),
              "qk_norm_rope (cpp): gradients must have the shapes and dtype of q and k");
  const int64_t B = q.size(0), S = q.size(1), D = q.size(3);
  auto contiguous = q.options().memory_format(at::MemoryFormat::Contiguous);
  at::Tensor out_q = at::empty(q.sizes(), contiguous), out_k = at::empty(k.sizes(), contiguous);
  std::vector<at::Tensor> result{out_q, out_k};
  const auto acc_dtype = q.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  const int64_t n_blocks = (B * S + kTokenBlock - 1) / kTokenBlock;
  // One row per block (at least one: no tokens give zero weight gradients).
  const int64_t rows = std::max<int64_t>(n_blocks, 1);
  at::Tensor dw_q = at::zeros({rows, D}, q.options().dtype(acc_dtype));
  at::Tensor dw_k = at::zeros({rows, D}, q.options().dtype(acc_dtype));
  if (B * S > 0) {
    AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, q.scalar_type(), "qk_norm_rope",
                                    [&] {
      using acc_t = acc_type_t<scalar_t>;
      const at::Tensor a = angles.to(acc_dtype);
      const at::Tensor wq = q_weight.to(acc_dtype).contiguous();
      const at::Tensor wk = k_weight.to(acc_dtype).contiguous();
      std::vector<Heads<scalar_t>> tensors{heads_of<scalar_t>(q, grad_q, out_q),
                                           heads_of<scalar_t>(k, grad_k, out_k)};
      run<scalar_t, acc_t>(tensors, {wq.data_ptr<acc_t>(), wk.data_ptr<acc_t>()},
                           {dw_q.data_ptr<acc_t>(), dw_k.data_ptr<acc_t>()}, a, B, S, D,
                           layout, static_cast<acc_t>(eps), backward);
      // Blocks summed in order, one after another: the same sums for any thread count.
      for (at::Tensor* dw : {&dw_q, &dw_k}) {
        acc_t* rows = dw->data_ptr<acc_t>();
        for (int64_t blk = 1; blk < n_blocks; ++blk) {
          for (int64_t c = 0; c < D; ++c) {
            rows[c] += rows[blk * D + c];
          }
        }
      }
    });
  }
  if (backward) {
    result.push_back(dw_q[0].clone());
    result.push_back(dw_k[0].clone());
  }
  return result;
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> qk_norm_rope(const at::Tensor& q, const at::Tensor& k,
                                                const at::Tensor& q_weight,
                                                const at::Tensor& k_weight, double eps,
                                                const at::Tensor& angles, int64_t layout) {
  auto outs = qk_norm_rope_impl(nullptr, nullptr, q, k, q_weight, k_weight, eps, angles,
                                layout);
  return {outs[0], outs[1]};
}

std::vector<at::Tensor> qk_norm_rope_backward(const at::Tensor& grad_q,
                                              const at::Tensor& grad_k, const at::Tensor& q,
                                              const at::Tensor& k, const at::Tensor& q_weight,
                                              const at::Tensor& k_weight, double eps,
                                              const at::Tensor& angles, int64_t layout) {
  return qk_norm_rope_impl(&grad_q, &grad_k, q, k, q_weight, k_weight, eps, angles, layout);
}

}  // namespace paiworld
