"""The anchor-sampled relation loss (Latent 3D-REPA) in Triton, forward and gradient.

Math, per group ``g`` (rows ``i < M``, anchor slots ``a < K``, anchor row ``r_a = anchors[g, a]``)::

    n_i = max(|f_i|, 1e-12),  u_i = f_i / n_i             (model; teacher m_i, v_i likewise)
    S_f[i, a] = u_i . u_{r_a},   S_t[i, a] = v_i . v_{r_a},   d = S_f - S_t
    loss = sum_{g,i,a} l(d) / (G M K),   l = SmoothL1_beta,   h = l'(d)

Gradient, with ``c = dloss / (G M K)``::

    dL/du_i        = c sum_a h[i,a] u_{r_a}                     row share (every row)
    dL/du_{r_a}   += c sum_i h[i,a] u_i                          anchor share (every slot a)
    dL/df_i        = (dL/du_i - [|f_i| >= eps] (dL/du_i . u_i) u_i) / n_i
    dL/du_i . u_i  = c D_i,  D_i = sum_a h[i,a] S_f[i,a]         (row share)
                   = c E_a,  E_a = sum_i h[i,a] S_f[i,a]         (anchor share of slot a)

Layers: ``common`` (``@triton.jit`` helpers), ``forward`` (norms, loss), ``gradient`` (anchor
and row shares), ``tiles`` (tile policy), ``launch`` (launchers), ``op`` (custom ops,
autograd and the backend's ``relation_loss``). Every reduction runs in a fixed order (the only
atomics are ticket counters, which decide who adds the partials, not their order): loss and
gradient are bitwise reproducible. FLOPs: loss ``2MK(C1+C2)G``, gradient ``4MKC1G``.
"""
