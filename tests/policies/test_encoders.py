"""Encoders: the split/commuted EdgeConv equals the textbook edge tensor, values and gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from policies.encoders import (
    EdgeConvEncoder,
    ImageEncoder,
    ObservationEncoder,
    PointNetEncoder,
    knn_indices_torch,
    neighbour_max,
)
from policies.preprocess import knn_indices

torch.set_num_threads(1)


def _cloud(b: int = 2, n: int = 96, seed: int = 0) -> torch.Tensor:
    return torch.randn(b, n, 3, generator=torch.Generator().manual_seed(seed))


@pytest.mark.parametrize("edge_channels", [(24,), (16, 24)])
def test_edgeconv_matches_the_materialised_edge_tensor(edge_channels: tuple[int, ...]) -> None:
    torch.manual_seed(0)
    enc = EdgeConvEncoder(k=8, edge_channels=edge_channels, proj_channels=32, out_dim=16).double()
    points = _cloud().double().requires_grad_(True)
    knn = knn_indices_torch(points.detach(), 8)

    fast = enc.point_features(points, knn)
    ref = enc.reference_point_features(points, knn)
    torch.testing.assert_close(fast, ref, rtol=1e-12, atol=1e-12)

    # the gradients the optimiser sees are the textbook ones, for weights and inputs alike
    w = torch.randn_like(fast)
    g_fast = torch.autograd.grad((fast * w).sum(), [points, *enc.parameters()], allow_unused=True)
    g_ref = torch.autograd.grad((ref * w).sum(), [points, *enc.parameters()], allow_unused=True)
    for a, b in zip(g_fast, g_ref, strict=True):
        if a is None or b is None:
            assert a is None and b is None
            continue
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_neighbour_max_is_a_gather_max() -> None:
    values = torch.randn(2, 20, 5, generator=torch.Generator().manual_seed(1))
    knn = torch.randint(0, 20, (2, 20, 4), generator=torch.Generator().manual_seed(2))
    expected = torch.stack([values[b][knn[b]].amax(dim=1) for b in range(2)])
    torch.testing.assert_close(neighbour_max(values, knn), expected)
    v = values.clone().requires_grad_(True)
    neighbour_max(v, knn).sum().backward()
    v2 = values.clone().requires_grad_(True)
    torch.stack([v2[b][knn[b]].amax(dim=1) for b in range(2)]).sum().backward()
    torch.testing.assert_close(v.grad, v2.grad)


def test_torch_knn_agrees_with_the_cached_scipy_knn() -> None:
    points = _cloud(1, 200, seed=3)
    a = knn_indices_torch(points, 6)[0].numpy()
    b = knn_indices(points[0].numpy(), 6)
    assert all(set(x) == set(y) for x, y in zip(a, b, strict=True))


def test_point_encoders_are_permutation_invariant() -> None:
    torch.manual_seed(0)
    points = _cloud(1, 128, seed=4)
    perm = torch.randperm(128)
    inv = torch.argsort(perm)
    knn = knn_indices_torch(points, 8)
    knn_perm = inv[knn[:, perm]]  # same neighbourhoods, renumbered
    edge = EdgeConvEncoder(k=8, edge_channels=(16,), proj_channels=32, out_dim=16).eval()
    pointnet = PointNetEncoder(channels=(16, 32), out_dim=16).eval()
    with torch.no_grad():
        a = edge({"points": points, "knn": knn})
        b = edge({"points": points[:, perm], "knn": knn_perm})
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(
            pointnet({"points": points}), pointnet({"points": points[:, perm]}), rtol=1e-5, atol=1e-5
        )
        # and the features depend on the geometry
        assert not torch.allclose(a, edge({"points": points * 1.5}))


def test_image_encoder_and_fusion_shapes() -> None:
    torch.manual_seed(0)
    img = ImageEncoder(channels=(8, 16), num_keypoints=4, groups=4, out_dim=12)
    assert img({"image": torch.rand(3, 3, 32, 32)}).shape == (3, 12)
    with pytest.raises(ValueError, match=r"expected \(B, 3, H, W\)"):
        img({"image": torch.rand(3, 32, 32)})
    fused = ObservationEncoder(
        encoder="edgeconv",
        encoder_kwargs={"k": 4, "edge_channels": (8,), "proj_channels": 8, "out_dim": 6},
        n_obs_steps=2,
        pose_dim=9,
        pose_out=5,
    )
    obs = {"points": torch.randn(3, 2, 32, 3), "pose": torch.randn(3, 2, 9)}
    out = fused(obs)
    assert out.shape == (3, fused.out_dim) == (3, 2 * (6 + 5))
    # each observation step lands in its own slice: changing step 0 leaves step 1's slice alone
    obs2 = {"points": obs["points"].clone(), "pose": obs["pose"].clone()}
    obs2["pose"][:, 0] += 1.0
    out2 = fused(obs2)
    torch.testing.assert_close(out[:, 11:], out2[:, 11:])
    assert not torch.allclose(out[:, :11], out2[:, :11])


def test_edgeconv_rejects_bad_shapes() -> None:
    enc = EdgeConvEncoder(k=4, edge_channels=(8,), proj_channels=8, out_dim=4)
    with pytest.raises(ValueError, match=r"expected \(B, N, 3\)"):
        enc.point_features(torch.randn(2, 10, 2))
    with pytest.raises(ValueError, match="knn"):
        enc.point_features(torch.randn(2, 10, 3), torch.zeros(2, 10, 3, dtype=torch.long))
    assert np.isfinite(enc({"points": torch.randn(2, 10, 3)}).detach().numpy()).all()
