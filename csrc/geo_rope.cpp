// Geo-RoPE on CPU tensors, forward and backward.
//
// Pair p of a head of width D = 4n has angle theta[b, s, p]:
//   p <  n (ray half):  rays[b, s, p % 3] * ray_freqs[p]
//   p >= n (pose half): pose[b, s / L, j % 12] * pose_freqs[j],  j = p - n
// and (x1, x2) -> (x1 cos - x2 sin, x1 sin + x2 cos). The derivative is the transposed
// rotation, i.e. the same map with sin negated, so backward is this kernel with inverse=true.
//
// Layout of the pairs: interleaved, pair p is channels (2p, 2p + 1); rotate-half, pair j of
// each half of width 2n is channels (j, j + n) of that half (ray half first).
//
// Work split: one task per token (b, s). The ray angles' cos/sin are computed once per token
// and the pose angles' once per (b, view); every head of every tensor (q and k) reuses them.
#include "paiworld_cpu.h"
#include "rotary.h"

#include <ATen/Parallel.h>

#include <array>
#include <cmath>
#include <vector>

namespace paiworld {
namespace {

constexpr int64_t kMaxPairs = 128;        // D <= 256, so at most 128 pairs per head
constexpr int64_t kGrainElements = 32768;  // elements per parallel task (ATen's GRAIN_SIZE)

using rotary::TokenTensor;

// Rotates one head: y = R(theta) x with cos table c and (signed) sin table s, one entry per
// pair, ray pairs first. kUnitStride lets the compiler vectorise the common stride_d == 1 case.
template <typename scalar_t, typename acc_t, bool kUnitStride>
inline void rotate_head(const scalar_t* __restrict__ x, int64_t stride_d,
                        scalar_t* __restrict__ y, const acc_t* __restrict__ c,
                        const acc_t* __restrict__ s, int64_t n, bool interleaved) {
  const int64_t sd = kUnitStride ? 1 : stride_d;
  if (interleaved) {
    for (int64_t p = 0; p < 2 * n; ++p) {
      const acc_t x1 = static_cast<acc_t>(x[2 * p * sd]);
      const acc_t x2 = static_cast<acc_t>(x[(2 * p + 1) * sd]);
      y[2 * p] = static_cast<scalar_t>(x1 * c[p] - x2 * s[p]);
      y[2 * p + 1] = static_cast<scalar_t>(x1 * s[p] + x2 * c[p]);
    }
    return;
  }
  for (int64_t half = 0; half < 2; ++half) {
    const scalar_t* xh = x + half * 2 * n * sd;
    scalar_t* yh = y + half * 2 * n;
    const acc_t* ch = c + half * n;
    const acc_t* sh = s + half * n;
    for (int64_t j = 0; j < n; ++j) {
      const acc_t x1 = static_cast<acc_t>(xh[j * sd]);
      const acc_t x2 = static_cast<acc_t>(xh[(j + n) * sd]);
      yh[j] = static_cast<scalar_t>(x1 * ch[j] - x2 * sh[j]);
      yh[j + n] = static_cast<scalar_t>(x1 * sh[j] + x2 * ch[j]);
    }
  }
}

template <typename scalar_t>
void rotate_tokens(const std::vector<TokenTensor<scalar_t>>& tensors, const at::Tensor& rays,
                   const at::Tensor& pose, const at::Tensor& ray_freqs,
                   const at::Tensor& pose_freqs, int64_t B, int64_t S, int64_t H, int64_t D,
                   int64_t num_views, bool interleaved, bool inverse) {
  using acc_t = acc_type_t<scalar_t>;
  const auto acc_dtype = c10::CppTypeToScalarType<acc_t>::value;
  // Geometry in the compute dtype (a no-op for float32 geometry and tokens), read by strides.
  const at::Tensor r = rays.to(acc_dtype);
  const at::Tensor rf = ray_freqs.to(acc_dtype).contiguous();
  const at::Tensor pf = pose_freqs.to(acc_dtype).contiguous();
  const at::Tensor pz = pose.to(acc_dtype);
  const int64_t n = D / 4;
  const int64_t L = S / num_views;
  const acc_t sign = inverse ? acc_t(-1) : acc_t(1);

  // cos / signed sin of the pose angles, once per (b, view): (B, V, n) each.
  std::vector<acc_t> pose_cos(B * num_views * n), pose_sin(B * num_views * n);
  {
    const acc_t* pp = pz.data_ptr<acc_t>();
    const acc_t* pfp = pf.data_ptr<acc_t>();
    const int64_t sb = pz.stride(0), sv = pz.stride(1), sc = pz.stride(2);
    for (int64_t bv = 0; bv < B * num_views; ++bv) {
      const acc_t* row = pp + (bv / num_views) * sb + (bv % num_views) * sv;
      for (int64_t j = 0; j < n; ++j) {
        const acc_t a = row[(j % 12) * sc] * pfp[j];
        pose_cos[bv * n + j] = std::cos(a);
        pose_sin[bv * n + j] = sign * std::sin(a);
      }
    }
  }

  const acc_t* rp = r.data_ptr<acc_t>();
  const acc_t* rfp = rf.data_ptr<acc_t>();
  const int64_t rsb = r.stride(0), rss = r.stride(1), rsc = r.stride(2);
  const int64_t grain = std::max<int64_t>(1, kGrainElements / std::max<int64_t>(1, H * D));

  at::parallel_for(0, B * S, grain, [&](int64_t begin, int64_t end) {
    std::array<acc_t, kMaxPairs> c, s;
    for (int64_t t = begin; t < end; ++t) {
      const int64_t b = t / S, tok = t % S;
      const acc_t* ray = rp + b * rsb + tok * rss;
      for (int64_t j = 0; j < n; ++j) {
        const acc_t a = ray[(j % 3) * rsc] * rfp[j];
        c[j] = std::cos(a);
        s[j] = sign * std::sin(a);
      }
      const int64_t bv = b * num_views + tok / L;
      for (int64_t j = 0; j < n; ++j) {
        c[n + j] = pose_cos[bv * n + j];
        s[n + j] = pose_sin[bv * n + j];
      }
      rotary::for_each_head(tensors, t, b, tok, H, D,
                            [&](auto unit, const scalar_t* x, int64_t sd, scalar_t* y) {
        rotate_head<scalar_t, acc_t, decltype(unit)::value>(x, sd, y, c.data(), s.data(), n,
                                                            interleaved);
      });
    }
  });
}

void check_inputs(const at::Tensor& x, const at::Tensor& rays, const at::Tensor& pose,
                  const at::Tensor& ray_freqs, const at::Tensor& pose_freqs,
                  int64_t num_views) {
  TORCH_CHECK(x.device().is_cpu(), "geo_rope (cpp): tokens must be CPU tensors, got ",
              x.device());
  TORCH_CHECK(x.dim() == 4, "geo_rope (cpp): tokens must be (B, S, H, D), got ", x.sizes());
  const int64_t B = x.size(0), S = x.size(1), D = x.size(3);
  TORCH_CHECK(D % 4 == 0 && D / 2 <= kMaxPairs,
              "geo_rope (cpp): head dim must be a multiple of 4 and <= 256, got ", D);
  TORCH_CHECK(num_views >= 1 && S % num_views == 0, "geo_rope (cpp): S=", S,
              " must be a multiple of num_views=", num_views);
  TORCH_CHECK(rays.sizes() == at::IntArrayRef({B, S, 3}), "geo_rope (cpp): rays must be ",
              at::IntArrayRef({B, S, 3}), ", got ", rays.sizes());
  TORCH_CHECK(pose.sizes() == at::IntArrayRef({B, num_views, 12}),
              "geo_rope (cpp): pose must be ", at::IntArrayRef({B, num_views, 12}), ", got ",
              pose.sizes());
  TORCH_CHECK(ray_freqs.sizes() == at::IntArrayRef({D / 4}) &&
                  pose_freqs.sizes() == at::IntArrayRef({D / 4}),
              "geo_rope (cpp): ray_freqs and pose_freqs must be (D/4,) = (", D / 4, ",)");
  for (const at::Tensor* g : {&rays, &pose, &ray_freqs, &pose_freqs}) {
    TORCH_CHECK(g->device().is_cpu(), "geo_rope (cpp): geometry must be on the CPU");
    TORCH_CHECK(g->scalar_type() == at::kFloat || g->scalar_type() == at::kDouble,
                "geo_rope (cpp): geometry must be float32 or float64, got ",
                g->scalar_type());
  }
}

std::vector<at::Tensor> rotate(const std::vector<at::Tensor>& xs, const at::Tensor& rays,
                               const at::Tensor& pose, const at::Tensor& ray_freqs,
                               const at::Tensor& pose_freqs, int64_t num_views,
                               bool interleaved, bool inverse) {
  const at::Tensor& x0 = xs.front();
  check_inputs(x0, rays, pose, ray_freqs, pose_freqs, num_views);
  const int64_t B = x0.size(0), S = x0.size(1), H = x0.size(2), D = x0.size(3);
  return rotary::rotate_tensors(xs, "geo_rope", [&](const auto& tensors) {
    using scalar_t = typename std::decay_t<decltype(tensors)>::value_type::scalar;
    rotate_tokens<scalar_t>(tensors, rays, pose, ray_freqs, pose_freqs, B, S, H, D,
                            num_views, interleaved, inverse);
  });
}

}  // namespace

at::Tensor geo_rope(const at::Tensor& x, const at::Tensor& rays, const at::Tensor& pose,
                    const at::Tensor& ray_freqs, const at::Tensor& pose_freqs,
                    int64_t num_views, bool interleaved, bool inverse) {
  return rotate({x}, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, inverse)[0];
}

std::tuple<at::Tensor, at::Tensor> geo_rope_qk(const at::Tensor& q, const at::Tensor& k,
                                               const at::Tensor& rays, const at::Tensor& pose,
                                               const at::Tensor& ray_freqs,
                                               const at::Tensor& pose_freqs,
                                               int64_t num_views, bool interleaved,
                                               bool inverse) {
  auto outs = rotate({q, k}, rays, pose, ray_freqs, pose_freqs, num_views, interleaved, inverse);
  return {outs[0], outs[1]};
}

}  // namespace paiworld
