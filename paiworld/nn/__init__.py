"""``paiworld.nn``: thin PyTorch modules of a multi-view world-model DiT over ``paiworld.ops``.

Every module is plain ``torch.nn`` around the fused ops (``ops.geo_rope_qk``,
``ops.cross_view_attention``, ``ops.latent_3d_repa_loss``), so ``torch.compile`` sees the
registered ``paiworld::`` ops of the triton/cpp backends as opaque ops and traces the
``"reference"`` backend as plain PyTorch. Conventions follow ``docs/conventions.md``: OpenCV
cameras, world-to-camera ``x_cam = R x_world + t``, intrinsics in pixels of the token grid;
per frame, tokens are view-major and row-major over each view's ``(h, w)`` token grid.

Shapes: ``B`` batch, ``T`` latent frames, ``V`` views, ``(h, w)`` the latent grid,
``(h', w') = (h/p, w/p)`` the token grid (patch size ``p``), ``L = h' w'`` tokens per view,
``N = V L`` tokens per frame, ``C`` channels, ``H`` heads, ``D`` head dim.

Cameras (``cameras.py``)
    ``Cameras(K, R, t, grid_hw)``: ``K``, ``R`` ``(B, T, V, 3, 3)``, ``t`` ``(B, T, V, 3)``,
    float32/float64, ``K`` on the token grid ``grid_hw = (h', w')``; moving cameras (a wrist
    camera) simply differ per frame. Rays and pose are computed once, at construction.
    ``.rays() -> (B*T, V*h'*w', 3)`` unit world rays,
    ``.pose() -> (B*T, V, 12)`` pose features, ``.project(points (B, T, P, 3)) ->
    (uv (B, T, V, P, 2), depth (B, T, V, P))``, ``.select_frames(start, stop)``,
    ``.to(device, dtype)``; properties ``B, T, V, grid_hw, dtype, device``.
    ``Cameras.from_image_intrinsics(K_img, image_hw, R, t, grid_hw)`` rescales image-pixel
    intrinsics with ``paiworld.scale_intrinsics``.

Rotary embeddings (``rope.py``)
    ``GeoRoPE(head_dim, learnable_scale=False, *, interleaved=True, backend="auto",
    **frequency_kwargs)``: buffers ``ray_freqs``/``pose_freqs`` ``(D/4,)`` float32 from
    ``paiworld.geo_rope_frequencies`` (``learnable_scale=True`` adds learned per-frequency
    log-scales ``ray_log_scale``/``pose_log_scale``, zero at init, that receive gradients
    through a custom backward around the op); ``forward(q, k, cameras=None, *, rays=None,
    pose=None, num_views=None) -> (q_rot, k_rot)`` on ``(B*T, V*L, H, D)`` via
    ``ops.geo_rope_qk``; ``.frequencies()`` gives the ladders in use.
    ``Rope3D(head_dim, *, theta=10000.0, axes_dims=None)``: standard 3D ``(t, h, w)`` RoPE in
    plain torch; ``forward(q, k, num_frames, grid_hw, *, frame_offset=0)`` on
    ``(N, T*h'*w', H, D)``; ``.angles(...) -> (T*h'*w', D/2)``.

Attention (``attention.py``; ``C = dim``, ``D = dim / num_heads``, ``D % 4 == 0``)
    Every attention module also takes ``num_kv_heads`` (GQA/MQA), ``fused_qkv`` (one qkv
    linear, or ``q_proj``/``k_proj``/``v_proj``) and ``qkv_bias``.
    ``SpatialConcatAttention(dim, num_heads, *, qk_norm=True, learnable_rope_scale=False,
    backend="auto")``: joint self-attention over all ``V*L`` tokens of each frame (the views
    concatenated), Geo-RoPE from the cameras (fused into ``ops.cross_view_attention``);
    ``forward(x (B, T, V, L, C), cameras, view_mask=None) -> (B, T, V, L, C)`` (no norm, gate
    or residual; ``view_mask`` bool ``(V, V)`` or ``(B, V, V)``: which views see which).
    ``TemporalAttention(dim, num_heads, *, qk_norm=True, rope_theta=10000.0, causal=False,
    backend="auto")``: per-view self-attention over the ``T*L`` tokens of one view's clip with
    a 3D RoPE, block-causal over frames with ``causal``; ``forward(x (B*V, T, L, C), grid_hw,
    *, frame_offset=0) -> (B*V, T, L, C)``; the attention itself is the overridable method
    ``attend(q, k, v, frame_tokens)`` on ``(B*V, T*L, H, D)`` (the seam for sequence-parallel
    frame sharding; ``frame_offset`` is the global index of the first local frame).
    ``CrossViewAttention(dim, num_heads, cond_dim, *, qk_norm=True,
    learnable_rope_scale=False, backend="auto")``: LayerNorm, AdaLN-Zero modulation from
    ``cond (B, cond_dim)``, qkv, per-head RMSNorm of q and k, Geo-RoPE inside
    ``ops.cross_view_attention``, output projection, gated residual;
    ``forward(x (B, T, V, L, C), cond, cameras, view_mask=None) -> (B, T, V, L, C)``, exactly
    ``x`` at init.

DiT (``dit.py``)
    ``MultiViewDiTConfig`` (frozen dataclass): ``latent_channels, patch_size, dim, depth,
    num_heads, cross_view_layers (tuple of block indices), spatial_concat_period (block i
    uses spatial-concat attention instead of temporal attention when
    (i + 1) % period == 0; 0 never), text_dim, action_channels (0: no action maps),
    repa_layer (block index whose output is the REPA feature, or None), mlp_ratio,
    attention_backend, qk_norm, learnable_rope_scale, rope_theta, time_embed_dim,
    num_kv_heads, fused_qkv, qkv_bias, causal_frames``.
    ``MultiViewDiTBlock(dim, num_heads, cond_dim, *, mlp_ratio=4.0, spatial_concat=False,
    cross_view=False, qk_norm=True, learnable_rope_scale=False, rope_theta=10000.0,
    backend="auto")``: AdaLN-Zero [temporal | spatial-concat] attention, optional
    ``CrossViewAttention``, AdaLN-Zero MLP; ``forward(x (B, T, V, L, C), cond (B, cond_dim),
    cameras, *, frame_offset=0)``; identity at init. ``block.attn`` is the
    ``TemporalAttention`` (or ``SpatialConcatAttention``), ``block.cross_view`` the
    ``CrossViewAttention`` or None.
    ``MultiViewDiT(config)``: ``forward(latent (B, V, C, T, h, w), s (B,) or (B, T), text
    (B, text_dim), cameras, *, action_maps=None (B, V, A, T, h, w), return_features=False,
    frame_offset=0, view_mask=None) -> velocity (B, V, C, T, h, w)`` (and ``features (B, T*N,
    dim)``, frames contiguous, with ``return_features=True``). ``cameras.grid_hw`` must be
    the token grid.
    ``timestep_embedding(s, dim)``: sinusoidal embedding of flow time ``s in [0, 1]``.

Flow matching (``flow.py``; ``s = 1`` is noise, ``s = 0`` data)
    ``flow_matching_loss(model, z0, *, s=None, noise=None, generator=None,
    return_features=False, **model_kwargs)``: ``z_s = (1 - s) z0 + s eps``, target
    ``eps - z0``, MSE; calls ``model(z_s, s, **model_kwargs)``; returns ``loss`` (0-d
    float32) or ``(loss, features)``.
    ``euler_sample(model, noise, num_steps, **model_kwargs)``: Euler from ``s = 1`` to
    ``s = 0`` on a uniform grid; returns the sample.

Latent 3D-REPA (``repa.py``)
    ``REPAProjector(model_dim, teacher_dim, *, hidden_dim=None, kernel_size=3)``: 3D-conv
    projector over ``(T, h', w')`` per view; ``forward(features (B, T*N, model_dim), *,
    num_frames, grid_hw) -> (B, T*N, teacher_dim)`` (``V`` follows from the shapes).
    ``align_teacher_features(feats (B, V, T', h', w', C), num_frames, grid_hw) ->
    (B, T*V*h'*w', C)``: teacher features resized in time and space (area when shrinking,
    linear when growing, per axis group) to the token grid, in the model's token order.
    ``Latent3DREPA(model_dim, teacher_dim, spatial_anchors=256, temporal_anchors=1024,
    weight=0.5, *, beta=1.0, hidden_dim=None, backend="auto")``: ``forward(features,
    teacher_feats (B, V, T', h', w', C_t), *, num_frames, grid_hw, generator=None) ->
    (weight * (spatial + temporal), {"spatial": .., "temporal": ..})`` (parts unweighted);
    the teacher is aligned, detached and never receives a gradient; ``.projector`` is its
    ``REPAProjector``. Under ``torch.compile`` pass ``generator=None`` (anchors from the
    global RNG): dynamo cannot trace a ``torch.Generator`` argument.

Action maps (``action_maps.py``)
    ``render_action_maps(points_world (B, T, P, 3), gripper (B, T, P), cameras, *,
    sigma=1.0, out_hw=None) -> (B, V, P + 1, T, h, w)``: each end-effector point projected
    into each camera (pinhole, K R t; ``out_hw`` defaults to ``cameras.grid_hw``, e.g. pass
    the latent grid) and splatted as a Gaussian of ``sigma`` pixels (peak 1); channel ``P``
    is the gripper state painted on the same blobs. Points behind a camera render nothing.
    So ``config.action_channels = P + 1``.

Building blocks (``layers.py``, not re-exported): ``HeadRMSNorm``, ``AdaLNModulation``
(zero-initialised ``Linear(SiLU(cond))`` chunks), ``modulate``, ``QKVProjection``,
``FeedForward``.

Backends: every module takes the ``backend`` of ``ops.cross_view_attention`` (``"auto"``,
``"triton"``, ``"cpp"``, ``"sdpa"``, ``"reference"``); its Geo-RoPE uses the same backend of
``ops.geo_rope_qk`` (``"auto"`` for ``"sdpa"``).
"""
from .action_maps import render_action_maps
from .attention import CrossViewAttention, SpatialConcatAttention, TemporalAttention
from .cameras import Cameras
from .dit import MultiViewDiT, MultiViewDiTBlock, MultiViewDiTConfig, timestep_embedding
from .flow import euler_sample, flow_matching_loss
from .repa import Latent3DREPA, REPAProjector, align_teacher_features
from .rope import GeoRoPE, Rope3D

__all__ = [
    "Cameras",
    "GeoRoPE",
    "Rope3D",
    "SpatialConcatAttention",
    "TemporalAttention",
    "CrossViewAttention",
    "MultiViewDiTConfig",
    "MultiViewDiTBlock",
    "MultiViewDiT",
    "timestep_embedding",
    "flow_matching_loss",
    "euler_sample",
    "REPAProjector",
    "align_teacher_features",
    "Latent3DREPA",
    "render_action_maps",
]
