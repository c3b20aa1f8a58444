// Per-head RMSNorm followed by rotary embedding of q and k on CPU tensors, forward and
// backward, from precomputed angles (the Python wrapper builds Geo-RoPE's angles from the
// geometry). Per token and head of x (q or k), weight w (D,), pair p of channels
// (c1(p), c2(p)) turning by angles[b, s, p]:
//   r = 1 / sqrt(mean(x^2) + eps),  n = w x r,  (y1, y2) = (n1 cos - n2 sin, n1 sin + n2 cos)
// Backward with g = dL/dy: dn = R(-angle) g, u = w dn,
//   dx = r u - r^3 x (u . x) / D,   dw = sum over tokens and heads of dn x r.
// Pair layouts (layout argument): 0 interleaved (2p, 2p + 1); 1 rotate-half (p, p + D/2);
// 2 Geo-RoPE's rotate-half within each half: (j, j + D/4) in the ray half, then the pose half.
//
// Each head is gathered into pair order (x1[p], x2[p]) in the compute dtype, so the math runs
// on contiguous arrays and vectorises for every layout; the layout and the common head dims
// are template parameters. Weights and weight gradients stay in pair order. cos / sin come
// from at::cos / at::sin of the angles and serve every head of q and k. Work: tasks of
// kTokenBlock tokens; the weight gradients are summed per block (in token order), then over
// the blocks in order, so they do not depend on the thread count.
#include "paiworld_cpu.h"

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/cos.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/sin.h>
#include <ATen/ops/zeros.h>
#include <c10/util/bit_cast.h>

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <type_traits>
#include <vector>

namespace paiworld {
namespace {

constexpr int64_t kTokenBlock = 16;
constexpr int64_t kMaxPairs = 128;  // D <= 256 (paiworld.ops checks; check() here too)
constexpr int64_t kGroup = 8;       // heads normed together in the forward of 16-bit tokens
constexpr int kInterleaved = 0, kRotateHalf = 1, kGeoHalves = 2;

// Token loads and stores in the compute dtype. bfloat16 goes through its bits (rounded to
// nearest even, NaN kept as c10's quiet NaN) so that the loops vectorise; other dtypes as c10.
template <typename scalar_t, typename acc_t>
constexpr bool kBf16Bits = std::is_same_v<scalar_t, c10::BFloat16> && std::is_same_v<acc_t, float>;

template <typename acc_t, typename scalar_t>
inline acc_t load(const scalar_t& v) {
  if constexpr (kBf16Bits<scalar_t, acc_t>) {
    return c10::bit_cast<float>(static_cast<uint32_t>(v.x) << 16);
  }
  return static_cast<acc_t>(v);
}

template <typename scalar_t, typename acc_t>
inline void store(scalar_t& out, acc_t v) {
  if constexpr (kBf16Bits<scalar_t, acc_t>) {
    const uint32_t u = c10::bit_cast<uint32_t>(v);
    out.x = static_cast<uint16_t>(v != v ? 0x7FC0u : (u + 0x7FFFu + ((u >> 16) & 1u)) >> 16);
  } else {
    out = static_cast<scalar_t>(v);
  }
}

// The templates below take the layout and kP, a head's pairs: P at compile time for the common
// head dims, 0 to read P_rt at run time. for_pairs: f(c1, c2, p) for every pair p and its
// channels: (2p, 2p + 1), or blocks of m pairs (j, j + m) (m = P, or P / 2: Geo-RoPE's halves).
template <int kLayout, int64_t kP, typename F>
inline void for_pairs(int64_t P_rt, F&& f) {
  const int64_t P = kP > 0 ? kP : P_rt;
  if constexpr (kLayout == kInterleaved) {
#pragma omp simd
    for (int64_t p = 0; p < P; ++p) {
      f(2 * p, 2 * p + 1, p);
    }
  } else {
    const int64_t m = kLayout == kRotateHalf ? P : P / 2;
    for (int64_t o = 0; o < P; o += m) {
#pragma omp simd
      for (int64_t j = 0; j < m; ++j) {
        f(2 * o + j, 2 * o + j + m, o + j);
      }
    }
  }
}

// A vector of N acc_t (GCC / Clang vector extension) and the sum of its lanes, added in a
// tree of halves: a short dependency chain, and an order fixed by N.
template <typename acc_t, int64_t N>
struct Lanes {
  typedef acc_t type __attribute__((vector_size(N * sizeof(acc_t))));
};

template <typename acc_t, int64_t N>
inline acc_t tree_sum(const typename Lanes<acc_t, N>::type& v) {
  if constexpr (N > 1) {
    typename Lanes<acc_t, N / 2>::type lo, hi;
    std::memcpy(&lo, &v, sizeof(lo));
    std::memcpy(&hi, reinterpret_cast<const char*>(&v) + sizeof(lo), sizeof(hi));
    return tree_sum<acc_t, N / 2>(lo + hi);
  }
  return v[0];
}

// sum over p < P of f(at), at(a) reading a[p]: f runs on 64-byte vectors (lane p mod width),
// then on the remaining pairs one by one; the order depends on P alone, not on the threads.
template <typename acc_t, typename F>
inline acc_t pair_sum(int64_t P, F&& f) {
  constexpr int64_t W = 64 / sizeof(acc_t);
  using V = typename Lanes<acc_t, W>::type;
  V lanes = {};
  int64_t p = 0;
  for (; p + W <= P; p += W) {
    lanes += f([&](const acc_t* a) {
      V v;
      std::memcpy(&v, a + p, sizeof(V));
      return v;
    });
  }
  acc_t tail = 0;
  for (; p < P; ++p) {
    tail += f([&](const acc_t* a) { return a[p]; });
  }
  return tree_sum<acc_t, W>(lanes) + tail;
}

// Gathers one head x into x1 | x2; returns its 1 / rms.
template <int kLayout, int64_t kP, typename scalar_t, typename acc_t>
inline acc_t load_head(const scalar_t* __restrict__ x, int64_t P_rt, acc_t eps,
                       acc_t* __restrict__ x1, acc_t* __restrict__ x2) {
  const int64_t P = kP > 0 ? kP : P_rt;
  for_pairs<kLayout, kP>(P, [&](int64_t c1, int64_t c2, int64_t p) {
    x1[p] = load<acc_t>(x[c1]);
    x2[p] = load<acc_t>(x[c2]);
  });
  const acc_t ss = pair_sum<acc_t>(P, [&](auto at) { return at(x1) * at(x1) + at(x2) * at(x2); });
  return acc_t(1) / std::sqrt(ss / acc_t(2 * P) + eps);
}

// A token tensor and, in the backward, its gradient (read by strides, channels unit-stride),
// its contiguous output, its weight w in pair order (D,) and its block rows of weight-gradient
// sums dw (backward).
template <typename scalar_t, typename acc_t>
struct Heads {
  const scalar_t* x;
  const scalar_t* g;
  scalar_t* out;
  int64_t H, sb, ss, sh, gb, gs, gh;
  const acc_t* w;
  acc_t* dw;  // (n_blocks, D): row blk holds block blk's sums in pair order
};

// Per-task scratch: a group of heads in pair order with their 1 / rms, one head's gradient and
// a block's weight-gradient sums (pair order); aligned, so the vector loops need no peeling.
template <typename acc_t>
struct Scratch {
  alignas(64) std::array<acc_t, kGroup * 2 * kMaxPairs> x;
  alignas(64) std::array<acc_t, 2 * kMaxPairs> g, dw;
  std::array<acc_t, kGroup> r;
};

// One head, gathered into x1 | x2 with its 1 / rms r: the forward writes y = R(angle) (w x r),
// the backward (g the head's gradient) y = dx, adding the head's weight gradient to s.dw.
template <int kLayout, int64_t kP, bool kBackward, typename scalar_t, typename acc_t>
inline void head(const acc_t* __restrict__ w, acc_t* __restrict__ x1, acc_t r,
                 const scalar_t* g, scalar_t* y, const acc_t* __restrict__ c,
                 const acc_t* __restrict__ sn, int64_t P_rt, Scratch<acc_t>& s) {
  const int64_t P = kP > 0 ? kP : P_rt;
  acc_t* __restrict__ x2 = x1 + P;
  if constexpr (!kBackward) {
#pragma omp simd
    for (int64_t p = 0; p < P; ++p) {
      const acc_t n1 = x1[p] * r * w[p], n2 = x2[p] * r * w[P + p];
      x1[p] = n1 * c[p] - n2 * sn[p];
      x2[p] = n1 * sn[p] + n2 * c[p];
    }
  } else {
    acc_t* __restrict__ d1 = s.g.data();
    acc_t* __restrict__ d2 = d1 + P;
    acc_t* __restrict__ dw = s.dw.data();
    for_pairs<kLayout, kP>(P, [&](int64_t c1, int64_t c2, int64_t p) {  // dn = R(-angle) g
      const acc_t g1 = load<acc_t>(g[c1]), g2 = load<acc_t>(g[c2]);
      d1[p] = g1 * c[p] + g2 * sn[p];
      d2[p] = g2 * c[p] - g1 * sn[p];
    });
    const acc_t ux = pair_sum<acc_t>(P, [&](auto at) {  // u . x / D
      return at(d1) * at(w) * at(x1) + at(d2) * at(w + P) * at(x2);
    }) / acc_t(2 * P);
    const acc_t r3 = r * r * r;
#pragma omp simd
    for (int64_t p = 0; p < P; ++p) {
      dw[p] += d1[p] * x1[p] * r;
      dw[P + p] += d2[p] * x2[p] * r;
      x1[p] = r * d1[p] * w[p] - r3 * x1[p] * ux;
      x2[p] = r * d2[p] * w[P + p] - r3 * x2[p] * ux;
    }
  }
  for_pairs<kLayout, kP>(P, [&](int64_t c1, int64_t c2, int64_t p) {
    store(y[c1], x1[p]);
    store(y[c2], x2[p]);
  });
}

// Every head of token t = (b, s) of tensor T (D 64 and 128 with their own loops). Heads go in
// groups, each group's norms first, so that their square roots and divisions overlap: groups
// of kGroup in the forward of 16-bit tokens (whose conversions lengthen each head's chain).
template <int kLayout, bool kBackward, typename scalar_t, typename acc_t>
inline void token_heads(const Heads<scalar_t, acc_t>& T, int64_t t, int64_t b, int64_t s,
                        const acc_t* c, const acc_t* sn, int64_t P, acc_t eps,
                        Scratch<acc_t>& w) {
  constexpr int64_t group = kBackward || std::is_same_v<scalar_t, acc_t> ? 1 : kGroup;
  const scalar_t* x = T.x + b * T.sb + s * T.ss;
  const scalar_t* g = kBackward ? T.g + b * T.gb + s * T.gs : x;  // read in the backward only
  scalar_t* y = T.out + t * T.H * 2 * P;
  auto heads = [&](auto pairs) {
    constexpr int64_t kP = decltype(pairs)::value;
    for (int64_t h0 = 0; h0 < T.H; h0 += group) {
      const int64_t n = std::min(group, T.H - h0);
      for (int64_t h = 0; h < n; ++h) {
        acc_t* xh = w.x.data() + h * 2 * P;
        w.r[h] = load_head<kLayout, kP>(x + (h0 + h) * T.sh, P, eps, xh, xh + P);
      }
      for (int64_t h = 0; h < n; ++h) {
        head<kLayout, kP, kBackward>(T.w, w.x.data() + h * 2 * P, w.r[h], g + (h0 + h) * T.gh,
                                     y + (h0 + h) * 2 * P, c, sn, P, w);
      }
    }
  };
  if (P == 32) {
    heads(std::integral_constant<int64_t, 32>{});
  } else if (P == 64) {
    heads(std::integral_constant<int64_t, 64>{});
  } else {
    heads(std::integral_constant<int64_t, 0>{});
  }
}

// All token blocks of q and k; cos / sin tables (Bt, S, P) contiguous, batch stride cs_b
// (0 for angles shared by the batch).
template <int kLayout, bool kBackward, typename scalar_t, typename acc_t>
void run(const std::array<Heads<scalar_t, acc_t>, 2>& tensors, const acc_t* cos_t,
         const acc_t* sin_t, int64_t cs_b, int64_t B, int64_t S, int64_t P, acc_t eps) {
  const int64_t n_tokens = B * S, n_blocks = (n_tokens + kTokenBlock - 1) / kTokenBlock;
  at::parallel_for(0, n_blocks, 1, [&](int64_t begin, int64_t end) {
    Scratch<acc_t> w;
    for (int64_t blk = begin; blk < end; ++blk) {
      for (const auto& T : tensors) {
        std::fill_n(w.dw.data(), 2 * P, acc_t(0));
        for (int64_t t = blk * kTokenBlock; t < std::min(n_tokens, (blk + 1) * kTokenBlock);
             ++t) {
          const int64_t b = t / S, s = t % S, row = (b * cs_b + s) * P;
          token_heads<kLayout, kBackward>(T, t, b, s, cos_t + row, sin_t + row, P, eps, w);
        }
        if constexpr (kBackward) {
          std::copy_n(w.dw.data(), 2 * P, T.dw + blk * 2 * P);
        }
      }
    }
  });
}

void check(const at::Tensor* grad_q, const at::Tensor* grad_k, const at::Tensor& q,
           const at::Tensor& k, const at::Tensor& q_weight, const at::Tensor& k_weight,
           const at::Tensor& angles, int64_t layout) {
  TORCH_CHECK(q.dim() == 4 && k.dim() == 4, "qk_norm_rope (cpp): q, k must be (B, S, H, D)");
  const int64_t B = q.size(0), S = q.size(1), D = q.size(3);
  TORCH_CHECK(q.device().is_cpu() && k.device().is_cpu() && k.size(0) == B && k.size(1) == S &&
                  k.size(3) == D && k.scalar_type() == q.scalar_type() &&
                  (!grad_q || (grad_q->sizes() == q.sizes() && grad_k->sizes() == k.sizes() &&
                               grad_q->scalar_type() == q.scalar_type() &&
                               grad_k->scalar_type() == q.scalar_type())),
              "qk_norm_rope (cpp): q (B, S, H, D), k (B, S, H_k, D) and their gradients must "
              "be CPU tensors of one dtype");
  TORCH_CHECK(D % 2 == 0 && D / 2 <= kMaxPairs && (layout != 2 || D % 4 == 0) && layout >= 0 &&
                  layout <= 2 && q_weight.numel() == D && k_weight.numel() == D &&
                  angles.dim() == 3 && (angles.size(0) == B || angles.size(0) == 1) &&
                  angles.size(1) == S && angles.size(2) == D / 2,
              "qk_norm_rope (cpp): head dim ", D, " (even, <= 256) does not fit layout ",
              layout, ", the weights (D,) or the angles (B or 1, S, D/2): ", angles.sizes());
}

template <typename scalar_t, typename acc_t>
Heads<scalar_t, acc_t> heads_of(const at::Tensor& x, const at::Tensor* g, at::Tensor& out,
                                const std::vector<acc_t>& w, at::Tensor& dw) {
  const at::Tensor& gs = g ? *g : x;  // the strides read in the backward only
  return {x.data_ptr<scalar_t>(), g ? g->data_ptr<scalar_t>() : nullptr,
          out.data_ptr<scalar_t>(), x.size(2), x.stride(0), x.stride(1), x.stride(2),
          gs.stride(0), gs.stride(1), gs.stride(2), w.data(), dw.data_ptr<acc_t>()};
}

// The kernels of one layout, dtype and direction; returns the pair order's channels (slot p:
// c1(p), slot P + p: c2(p)), by which the weights are read and their gradients written.
template <int kLayout, bool kBackward, typename scalar_t>
std::vector<int64_t> run_layout(const at::Tensor* grad_q, const at::Tensor* grad_k,
                                const at::Tensor& q, const at::Tensor& k,
                                const at::Tensor& q_weight, const at::Tensor& k_weight,
                                double eps, const at::Tensor& angles,
                                std::vector<at::Tensor>& result, at::Tensor& dw_q,
                                at::Tensor& dw_k) {
  using acc_t = acc_type_t<scalar_t>;
  const int64_t B = q.size(0), S = q.size(1), D = q.size(3), P = D / 2;
  std::vector<int64_t> order(D);
  for_pairs<kLayout, 0>(P, [&](int64_t c1, int64_t c2, int64_t p) {
    order[p] = c1;
    order[P + p] = c2;
  });
  if (B * S == 0) {
    return order;
  }
  // Angles shared by the batch (a batch of 1 or a stride-0 view): one table row per token.
  at::Tensor a = angles.size(0) > 1 && angles.stride(0) == 0 ? angles.narrow(0, 0, 1) : angles;
  a = a.to(c10::CppTypeToScalarType<acc_t>::value).contiguous();
  const at::Tensor cos_t = at::cos(a).contiguous(), sin_t = at::sin(a).contiguous();
  std::array<std::vector<acc_t>, 2> w;  // the weights in pair order
  for (int i = 0; i < 2; ++i) {
    const at::Tensor wi = (i ? k_weight : q_weight).to(a.scalar_type()).contiguous();
    for (int64_t j = 0; j < D; ++j) {
      w[i].push_back(wi.data_ptr<acc_t>()[order[j]]);
    }
  }
  // The loops read unit-stride channels: tensors with strided channels (not slices of a packed
  // qkv, whose channels stay unit-stride) are copied first.
  auto unit = [](const at::Tensor& t) { return t.stride(3) == 1 ? t : t.contiguous(); };
  const at::Tensor qx = unit(q), kx = unit(k);
  const at::Tensor gq = grad_q ? unit(*grad_q) : q, gk = grad_k ? unit(*grad_k) : k;
  const std::array<Heads<scalar_t, acc_t>, 2> tensors{
      heads_of<scalar_t, acc_t>(qx, grad_q ? &gq : nullptr, result[0], w[0], dw_q),
      heads_of<scalar_t, acc_t>(kx, grad_k ? &gk : nullptr, result[1], w[1], dw_k)};
  run<kLayout, kBackward>(tensors, cos_t.data_ptr<acc_t>(), sin_t.data_ptr<acc_t>(),
                          a.size(0) == 1 ? 0 : S, B, S, P, static_cast<acc_t>(eps));
  return order;
}

std::vector<at::Tensor> qk_norm_rope_impl(const at::Tensor* grad_q, const at::Tensor* grad_k,
                                          const at::Tensor& q, const at::Tensor& k,
                                          const at::Tensor& q_weight,
                                          const at::Tensor& k_weight, double eps,
                                          const at::Tensor& angles, int64_t layout) {
  check(grad_q, grad_k, q, k, q_weight, k_weight, angles, layout);
  const bool backward = grad_q != nullptr;
  const int64_t D = q.size(3);
  auto contiguous = q.options().memory_format(at::MemoryFormat::Contiguous);
  std::vector<at::Tensor> result{at::empty(q.sizes(), contiguous),
                                 at::empty(k.sizes(), contiguous)};
  const auto acc_dtype = q.scalar_type() == at::kDouble ? at::kDouble : at::kFloat;
  const int64_t n_blocks = (q.size(0) * q.size(1) + kTokenBlock - 1) / kTokenBlock;
  // Block rows of the weight gradients, every row written by its block.
  at::Tensor dw_q = at::empty({backward ? n_blocks : 0, D}, q.options().dtype(acc_dtype));
  at::Tensor dw_k = at::empty({backward ? n_blocks : 0, D}, q.options().dtype(acc_dtype));
  std::vector<int64_t> order;
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, q.scalar_type(), "qk_norm_rope",
                                  [&] {
    auto run_as = [&](auto layout_c, auto backward_c) {
      order = run_layout<decltype(layout_c)::value, decltype(backward_c)::value, scalar_t>(
          grad_q, grad_k, q, k, q_weight, k_weight, eps, angles, result, dw_q, dw_k);
    };
    auto run_dir = [&](auto layout_c) {
      backward ? run_as(layout_c, std::true_type{}) : run_as(layout_c, std::false_type{});
    };
    layout == kInterleaved  ? run_dir(std::integral_constant<int, kInterleaved>{})
    : layout == kRotateHalf ? run_dir(std::integral_constant<int, kRotateHalf>{})
                            : run_dir(std::integral_constant<int, kGeoHalves>{});
  });
  if (backward) {  // the block rows added in block order, into channel order
    for (at::Tensor* rows : {&dw_q, &dw_k}) {
      AT_DISPATCH_FLOATING_TYPES(rows->scalar_type(), "qk_norm_rope_dw", [&] {
        at::Tensor out = at::zeros({D}, rows->options());
        for (int64_t blk = 0; blk < n_blocks; ++blk) {
          for (int64_t i = 0; i < D; ++i) {
            out.data_ptr<scalar_t>()[order[i]] += rows->data_ptr<scalar_t>()[blk * D + i];
          }
        }
        result.push_back(out);
      });
    }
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
