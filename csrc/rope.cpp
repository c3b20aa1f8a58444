// Rotary embedding from precomputed angles on CPU tensors, forward and backward.
//
// Pair p < R/2 of a head (R = rotary_dim, even, 2 <= R <= D) turns by angles[b, s, p]:
//   forward:  (x1, x2) -> (x1 cos - x2 sin, x1 sin + x2 cos)
// and channels R .. D-1 are copied unchanged (bit-exact: no round trip through the compute
// type). The derivative in x is the transposed rotation, i.e. the same map with sin negated,
// so backward is this kernel with inverse=true (and the backward's backward is forward). The
// derivative in the angle (sum_h g2 y1 - g1 y2) is not computed here: angles get no gradient.
//
// Layout of the pairs: interleaved, pair p is channels (2p, 2p + 1); rotate-half (NeoX), pair
// p is channels (p, p + R/2).
//
// Work split: one task per token (b, s). The token's R/2 cos/sin are computed once and every
// head of every tensor (q and k) reuses them; every output element is written by exactly one
// task from its own inputs, so results do not depend on the thread count.
#include "paiworld_cpu.h"
#include "rotary.h"

#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

namespace paiworld {
namespace {

constexpr int64_t kGrainElements = 32768;  // elements per parallel task (ATen's GRAIN_SIZE)

using rotary::TokenTensor;

// Rotates one head: y = R(angle) x on the first R = 2 * half channels with cos table c and
// (signed) sin table s, one entry per pair; copies channels R .. D-1. kUnitStride lets the
// compiler vectorise the common stride_d == 1 case.
template <typename scalar_t, typename acc_t, bool kUnitStride>
inline void rotate_head(const scalar_t* __restrict__ x, int64_t stride_d,
                        scalar_t* __restrict__ y, const acc_t* __restrict__ c,
                        const acc_t* __restrict__ s, int64_t half, int64_t D,
                        bool interleaved) {
  const int64_t sd = kUnitStride ? 1 : stride_d;
  if (interleaved) {
    for (int64_t p = 0; p < half; ++p) {
      const acc_t x1 = static_cast<acc_t>(x[2 * p * sd]);
      const acc_t x2 = static_cast<acc_t>(x[(2 * p + 1) * sd]);
      y[2 * p] = static_cast<scalar_t>(x1 * c[p] - x2 * s[p]);
      y[2 * p + 1] = static_cast<scalar_t>(x1 * s[p] + x2 * c[p]);
    }
  } else {
    for (int64_t p = 0; p < half; ++p) {
      const acc_t x1 = static_cast<acc_t>(x[p * sd]);
      const acc_t x2 = static_cast<acc_t>(x[(p + half) * sd]);
      y[p] = static_cast<scalar_t>(x1 * c[p] - x2 * s[p]);
      y[p + half] = static_cast<scalar_t>(x1 * s[p] + x2 * c[p]);
    }
  }
  for (int64_t i = 2 * half; i < D; ++i) {  // pass-through channels, copied as stored
    y[i] = x[i * sd];
  }
}

template <typename scalar_t>
void rotate_tokens(const std::vector<TokenTensor<scalar_t>>& tensors, const at::Tensor& angles,
                   int64_t B, int64_t S, int64_t H, int64_t D, int64_t R, bool interleaved,
                   bool inverse) {
  using acc_t = acc_type_t<scalar_t>;
  const auto acc_dtype = c10::CppTypeToScalarType<acc_t>::value;
  // Angles in the compute dtype (a no-op when they already are), read by strides; a batch of
  // one broadcasts over B (stride 0, as an .expand'ed batch already has).
  const at::Tensor a = angles.to(acc_dtype);
  const acc_t* ap = a.data_ptr<acc_t>();
  const int64_t asb = a.size(0) == 1 ? 0 : a.stride(0), ass = a.stride(1), asp = a.stride(2);
  const int64_t half = R / 2;
  const acc_t sign = inverse ? acc_t(-1) : acc_t(1);
  const int64_t work = static_cast<int64_t>(tensors.size()) * H * D;  // elements per token
  const int64_t grain = std::max<int64_t>(1, kGrainElements / std::max<int64_t>(1, work));

  at::parallel_for(0, B * S, grain, [&](int64_t begin, int64_t end) {
    std::vector<acc_t> c(half), s(half);
    for (int64_t t = begin; t < end; ++t) {
      const int64_t b = t / S, tok = t % S;
      const acc_t* row = ap + b * asb + tok * ass;
      for (int64_t p = 0; p < half; ++p) {
        const acc_t angle = row[p * asp];
        c[p] = std::cos(angle);
        s[p] = sign * std::sin(angle);
      }
      rotary::for_each_head(tensors, t, b, tok, H, D,
                            [&](auto unit, const scalar_t* x, int64_t sd, scalar_t* y) {
        rotate_head<scalar_t, acc_t, decltype(unit)::value>(x, sd, y, c.data(), s.data(),
                                                            half, D, interleaved);
      });
    }
  });
}

void check_inputs(const at::Tensor& x, const at::Tensor& angles, int64_t rotary_dim) {
  TORCH_CHECK(x.device().is_cpu(), "rope (cpp): tokens must be CPU tensors, got ", x.device());
  TORCH_CHECK(x.dim() == 4, "rope (cpp): tokens must be (B, S, H, D), got ", x.sizes());
  const auto xt = x.scalar_type();
  TORCH_CHECK(xt == at::kHalf || xt == at::kBFloat16 || xt == at::kFloat || xt == at::kDouble,
              "rope (cpp): tokens must be float16, bfloat16, float32 or float64, got ", xt);
  const int64_t B = x.size(0), S = x.size(1), D = x.size(3);
  TORCH_CHECK(rotary_dim >= 2 && rotary_dim <= D && rotary_dim % 2 == 0,
              "rope (cpp): rotary_dim must be even with 2 <= rotary_dim <= D=", D, ", got ",
              rotary_dim);
  TORCH_CHECK(angles.device().is_cpu(), "rope (cpp): angles must be on the CPU, got ",
              angles.device());
  TORCH_CHECK(angles.scalar_type() == at::kFloat || angles.scalar_type() == at::kDouble,
              "rope (cpp): angles must be float32 or float64, got ", angles.scalar_type());
  TORCH_CHECK(angles.dim() == 3 && (angles.size(0) == B || angles.size(0) == 1) &&
                  angles.size(1) == S && angles.size(2) == rotary_dim / 2,
              "rope (cpp): angles must be (B or 1, S, rotary_dim/2) = (", B, " or 1, ", S, ", ",
              rotary_dim / 2, "), got ", angles.sizes());
}

std::vector<at::Tensor> rotate(const std::vector<at::Tensor>& xs, const at::Tensor& angles,
                               bool interleaved, int64_t rotary_dim, bool inverse) {
  const at::Tensor& x0 = xs.front();
  check_inputs(x0, angles, rotary_dim);
  const int64_t B = x0.size(0), S = x0.size(1), H = x0.size(2), D = x0.size(3);
  return rotary::rotate_tensors(xs, "rope", [&](const auto& tensors) {
    using scalar_t = typename std::decay_t<decltype(tensors)>::value_type::scalar;
    rotate_tokens<scalar_t>(tensors, angles, B, S, H, D, rotary_dim, interleaved, inverse);
  });
}

}  // namespace

at::Tensor rope(const at::Tensor& x, const at::Tensor& angles, bool interleaved,
                int64_t rotary_dim, bool inverse) {
  return rotate({x}, angles, interleaved, rotary_dim, inverse)[0];
}

std::tuple<at::Tensor, at::Tensor> rope_qk(const at::Tensor& q, const at::Tensor& k,
                                           const at::Tensor& angles, bool interleaved,
                                           int64_t rotary_dim, bool inverse) {
  auto outs = rotate({q, k}, angles, interleaved, rotary_dim, inverse);
  return {outs[0], outs[1]};
}

}  // namespace paiworld
