// What the two rotary kernels (geo_rope.cpp: angles from camera geometry; rope.cpp: angles
// given) share: the tensors one call rotates, the walk over one token's heads, and the
// allocation and dtype dispatch around a kernel. Inputs are read by strides; outputs are new
// contiguous (B, S, H, D) tensors.
#pragma once

#include <ATen/Dispatch.h>
#include <ATen/ops/empty.h>

#include <type_traits>
#include <vector>

namespace paiworld {
namespace rotary {

// One tensor to rotate: input read by strides (elements), output contiguous (B, S, H, D).
template <typename scalar_t>
struct TokenTensor {
  using scalar = scalar_t;
  const scalar_t* in;
  scalar_t* out;
  int64_t stride_b, stride_s, stride_h, stride_d;
};

// Calls head(unit_stride, x, stride_d, y) for every head of flat token t = b * S + tok of
// every tensor: x the head's input, y its contiguous output row. unit_stride is a
// std::integral_constant, true for stride_d == 1, so the head loop compiles a vectorisable
// copy of itself for the common layout.
template <typename scalar_t, typename Head>
inline void for_each_head(const std::vector<TokenTensor<scalar_t>>& tensors, int64_t t,
                          int64_t b, int64_t tok, int64_t H, int64_t D, Head&& head) {
  for (const auto& tt : tensors) {
    const scalar_t* xin = tt.in + b * tt.stride_b + tok * tt.stride_s;
    scalar_t* yout = tt.out + t * H * D;
    for (int64_t h = 0; h < H; ++h) {
      if (tt.stride_d == 1) {
        head(std::true_type{}, xin + h * tt.stride_h, int64_t(1), yout + h * D);
      } else {
        head(std::false_type{}, xin + h * tt.stride_h, tt.stride_d, yout + h * D);
      }
    }
  }
}

// New outputs for xs (one shape, dtype and device: q and k), and kernel(tensors) run on them
// with tensors a std::vector<TokenTensor<scalar_t>> of the dispatched token type; nothing
// runs for empty tensors. op names the op in errors.
template <typename Kernel>
std::vector<at::Tensor> rotate_tensors(const std::vector<at::Tensor>& xs, const char* op,
                                       Kernel&& kernel) {
  const at::Tensor& x0 = xs.front();
  for (const auto& x : xs) {
    TORCH_CHECK(x.sizes() == x0.sizes() && x.scalar_type() == x0.scalar_type() &&
                    x.device() == x0.device(),
                op, "_qk (cpp): q and k must share shape, dtype and device");
  }
  std::vector<at::Tensor> outs;
  for (const auto& x : xs) {
    outs.push_back(at::empty(x.sizes(), x.options().memory_format(at::MemoryFormat::Contiguous)));
  }
  if (x0.numel() == 0) {
    return outs;
  }
  AT_DISPATCH_FLOATING_TYPES_AND2(at::kHalf, at::kBFloat16, x0.scalar_type(), "rotary_cpp", [&] {
    std::vector<TokenTensor<scalar_t>> tensors;
    for (size_t i = 0; i < xs.size(); ++i) {
      tensors.push_back({xs[i].data_ptr<scalar_t>(), outs[i].data_ptr<scalar_t>(),
                         xs[i].stride(0), xs[i].stride(1), xs[i].stride(2), xs[i].stride(3)});
    }
    kernel(tensors);
  });
  return outs;
}

}  // namespace rotary
}  // namespace paiworld
