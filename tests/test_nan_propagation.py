"""NaN in, NaN out: a NaN (or inf) in any input of an op gives the reference's NaN pattern on
every backend, never zeros or a finite answer."""
from __future__ import annotations

import pytest
import torch

from paiworld import ops, reference
from tests.utils import DEVICE, random_geometry

pytestmark = pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")

B, V, L, H, D = 1, 3, 5, 2, 32
S = V * L
# (tensor, index): a query row, a key, a value, a ray, a view's pose, a frequency.
PLACES = {
    "q": (0, 7, 1, 3), "k": (0, 2, 0, 9), "v": (0, 11, 1, 30),
    "rays": (0, 4, 0), "pose": (0, 1, 5), "ray_freqs": (2,),
}


def _backends(op, names):
    return [pytest.param(b, marks=pytest.mark.skipif(
        b not in ops.available_backends(op, DEVICE), reason=f"{b} unavailable on {DEVICE}"))
        for b in names]


def _inputs(where, value):
    tensors = {n: torch.randn(B, S, H, D, device=DEVICE) for n in "qkv"}
    tensors.update(zip(("rays", "pose", "ray_freqs", "pose_freqs"),
                       random_geometry(B, S, V, D)))
    tensors[where][PLACES[where]] = value
    return tensors


def _assert_same_pattern(name, out, ref):
    """The same elements NaN, and the same elements infinite, as the reference."""
    assert not bool(ref.isfinite().all()), f"{name}: the reference is finite"
    for kind, test in (("NaN", torch.isnan), ("inf", torch.isinf)):
        got, want = test(out), test(ref)
        assert torch.equal(got, want), (
            f"{name}: {int(got.sum())} {kind}, the reference {int(want.sum())} (of "
            f"{ref.numel()}); first difference at "
            f"{tuple(int(i) for i in (got != want).nonzero()[0])}")


@pytest.mark.parametrize("value", [float("nan"), float("inf")], ids=["nan", "inf"])
@pytest.mark.parametrize("where", list(PLACES))
@pytest.mark.parametrize("backend", _backends("cross_view_attention", ("triton", "sdpa", "cpp")))
def test_attention(backend, where, value):
    t = _inputs(where, value)
    kw = dict(num_views=V, rays=t["rays"], pose=t["pose"], ray_freqs=t["ray_freqs"],
              pose_freqs=t["pose_freqs"])
    out = ops.cross_view_attention(t["q"], t["k"], t["v"], backend=backend, **kw)
    ref = reference.cross_view_attention(t["q"].double(), t["k"].double(), t["v"].double(),
                                         **kw)
    _assert_same_pattern(f"{backend}, {value} in {where}", out, ref)


@pytest.mark.parametrize("where", ["q", "rays", "pose", "ray_freqs"])
@pytest.mark.parametrize("backend", _backends("geo_rope_qk", ("triton", "cpp")))
def test_geo_rope_qk(backend, where):
    t = _inputs(where, float("nan"))
    geo = (t["rays"], t["pose"], t["ray_freqs"], t["pose_freqs"])
    q_rot, k_rot = ops.geo_rope_qk(t["q"], t["k"], *geo, num_views=V, backend=backend)
    r_q, r_k = reference.geo_rope_qk(t["q"].double(), t["k"].double(), *geo, num_views=V)
    _assert_same_pattern(f"{backend}, NaN in {where}: q", q_rot, r_q)
    if where != "q":
        _assert_same_pattern(f"{backend}, NaN in {where}: k", k_rot, r_k)
