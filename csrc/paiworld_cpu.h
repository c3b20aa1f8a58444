// C++ CPU kernels of paiworld (the "cpp" backend): declarations shared by the kernel files
// and the pybind11 bindings. Inputs are CPU tensors of any strides; outputs are contiguous.
// Token math runs in float32 (float64 for float64 tokens), as in paiworld.reference.
#pragma once

#include <ATen/core/Tensor.h>

#include <tuple>
#include <type_traits>
#include <vector>

namespace paiworld {

// The type the kernels compute in for tokens of type scalar_t: double for double, else float.
template <typename scalar_t>
using acc_type_t = std::conditional_t<std::is_same_v<scalar_t, double>, double, float>;

// Geo-RoPE of one token tensor x (B, S, H, D): rotates every pair by +theta (forward) or by
// -theta (inverse = the backward pass, the transposed rotation). rays (B, S, 3),
// pose (B, V, 12), ray_freqs / pose_freqs (D/4,), float32 or float64.
at::Tensor geo_rope(const at::Tensor& x, const at::Tensor& rays, const at::Tensor& pose,
                    const at::Tensor& ray_freqs, const at::Tensor& pose_freqs,
                    int64_t num_views, bool interleaved, bool inverse);

// Geo-RoPE of q and k (same shape and dtype, strides may differ) with one geometry: the
// angles' cos/sin are computed once per token and shared by both tensors and all heads.
std::tuple<at::Tensor, at::Tensor> geo_rope_qk(const at::Tensor& q, const at::Tensor& k,
                                               const at::Tensor& rays, const at::Tensor& pose,
                                               const at::Tensor& ray_freqs,
                                               const at::Tensor& pose_freqs,
                                               int64_t num_views, bool interleaved,
                                               bool inverse);

// Rotary embedding of one token tensor x (B, S, H, D) by precomputed angles (B or 1, S, R/2),
// float32 or float64, R = rotary_dim (even, 2 <= R <= D): pair p turns by +angles[b, s, p]
// (forward) or by -angles[b, s, p] (inverse = the backward pass); channels R .. D-1 are
// copied. interleaved pairs channels (2p, 2p + 1), otherwise (p, p + R/2).
at::Tensor rope(const at::Tensor& x, const at::Tensor& angles, bool interleaved,
                int64_t rotary_dim, bool inverse);

// Rotary embedding of q and k (same shape and dtype, strides may differ) by one set of
// angles: each token's cos/sin are computed once and shared by both tensors and all heads.
std::tuple<at::Tensor, at::Tensor> rope_qk(const at::Tensor& q, const at::Tensor& k,
                                           const at::Tensor& angles, bool interleaved,
                                           int64_t rotary_dim, bool inverse);

// Per-head RMSNorm then rotary embedding of q (B, S, H, D) and k (B, S, H_k, D), one dtype,
// any strides: x -> R(angles) (w x / sqrt(mean(x^2) + eps)) with weights (D,) and angles
// (B or 1, S, D/2) float32/float64; layout 0 interleaved pairs, 1 rotate-half (p, p + D/2),
// 2 Geo-RoPE's rotate-half within each half. Outputs contiguous, in the tokens' dtype.
std::tuple<at::Tensor, at::Tensor> qk_norm_rope(const at::Tensor& q, const at::Tensor& k,
                                                const at::Tensor& q_weight,
                                                const at::Tensor& k_weight, double eps,
                                                const at::Tensor& angles, int64_t layout);

// Its backward given the outputs' gradients: {dq, dk, dq_weight, dk_weight}, the weight
// gradients (D,) in float32 (float64 for float64 tokens), deterministic.
std::vector<at::Tensor> qk_norm_rope_backward(const at::Tensor& grad_q,
                                              const at::Tensor& grad_k, const at::Tensor& q,
                                              const at::Tensor& k, const at::Tensor& q_weight,
                                              const at::Tensor& k_weight, double eps,
                                              const at::Tensor& angles, int64_t layout);

// Relation loss: mean over (g, i, a) of smooth_l1(S_model - S_teacher, beta) with
// S(f)[g, i, a] = cos(f[g, i], f[g, anchors[g, a]]). f_model (G, M, C1), f_teacher
// (G, M, C2), anchors (G, K) int64. Returns (loss, grad): loss 0-d float32 (float64 for
// float64 f_model); with compute_grad, grad = d loss / d f_model (G, M, C1) contiguous in the
// loss dtype (row and anchor shares), computed in the same pass; else an empty tensor.
std::tuple<at::Tensor, at::Tensor> relation_loss(const at::Tensor& f_model,
                                                 const at::Tensor& f_teacher,
                                                 const at::Tensor& anchors, double beta,
                                                 bool compute_grad);

}  // namespace paiworld
