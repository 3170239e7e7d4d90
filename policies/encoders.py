"""Observation encoders: Ours' EdgeConv, DP3's per-point MLP, DP-image's CNN, the end-effector pose MLP, and
the fusion of one of them with the pose into the conditioning vector o_t.

Every encoder takes a dict of batched tensors (leading axis B) and returns (B, out_dim); the registry
``ENCODERS`` maps a configuration name to its class.
"""

from __future__ import annotations

import itertools
from typing import Any, ClassVar

import torch
from torch import nn
from torch.nn import functional as F


def knn_indices_torch(points: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, 3) -> (B, N, k) indices of the k nearest neighbours, the point itself included.

    Run time uses this for a single cloud (a few ms at 1024 points); training passes cached indices.
    """
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points: expected (B, N, 3), got {tuple(points.shape)}")
    with torch.no_grad():
        d2 = torch.cdist(points, points)  # (B, N, N)
        return d2.topk(k, dim=-1, largest=False).indices


def _flat_neighbour_index(knn: torch.Tensor, n: int) -> torch.Tensor:
    """(B, N, K) per-cloud indices -> (B*N*K,) row indices into the (B*N, C) flattened batch."""
    offsets = torch.arange(knn.shape[0], device=knn.device).view(-1, 1, 1) * n
    return (knn + offsets).reshape(-1)


def gather_neighbours(values: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
    """values (B, N, C), knn (B, N, K) -> (B, N, K, C) with out[b, i, k] = values[b, knn[b, i, k]]."""
    b, n, c = values.shape
    # A row gather (index_select) is ~1.5x faster on CPU than torch.gather with an expanded index.
    rows = values.reshape(b * n, c).index_select(0, _flat_neighbour_index(knn, n))
    return rows.view(b, n, knn.shape[-1], c)


def neighbour_max(values: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
    """max_{j in N(i)} values[j], per channel: (B, N, C), (B, N, K) -> (B, N, C).

    With gradients the arg-max is found outside autograd, then only the winners are gathered, so the
    backward pass is a (B*N*C,) index-add instead of a (B, N, K, C) one. The gradient is the same: max
    routes its gradient to the arg-max (one of them on ties, as torch.max does).
    """
    if not (values.requires_grad and torch.is_grad_enabled()):
        return gather_neighbours(values, knn).amax(dim=2)
    b, n, c = values.shape
    with torch.no_grad():
        _, winner_k = gather_neighbours(values, knn).max(dim=2)  # (B, N, C) in 0..K-1
        source = torch.gather(knn, 2, winner_k)  # (B, N, C) point index of each channel's maximum
        offsets = torch.arange(b, device=knn.device).view(-1, 1, 1) * n
        flat = ((source + offsets) * c + torch.arange(c, device=knn.device)).reshape(-1)
    # 1-D index_select: its backward (index_add) is ~2.5x faster than torch.gather's scatter_add.
    return values.reshape(-1).index_select(0, flat).view(b, n, c)


class EdgeConvEncoder(nn.Module):
    """One EdgeConv layer h_i = max_j phi([p_i, p_j - p_i]) (DGCNN), per-point projection, max+mean pooling.

    The first linear layer never sees the (B, N, K, 6) edge tensor: W [p_i, p_j - p_i] =
    (W_a - W_b) p_i + W_b p_j, a per-point term plus a gathered per-neighbour term. With a one-layer
    phi (DGCNN's own EdgeConv: linear then LeakyReLU), the activation is monotone, so the max commutes
    with it: h_i = act(u_i + max_j v_j), and no (B, N, K, C) tensor takes part in autograd at all.
    Deeper phi materialise (B, N, K, C_1) after the split first layer.
    """

    input_key: ClassVar[str] = "points"

    def __init__(
        self,
        *,
        k: int = 16,
        edge_channels: tuple[int, ...] = (64,),
        proj_channels: int = 128,
        out_dim: int = 64,
    ) -> None:
        super().__init__()
        if k < 1 or not edge_channels:
            raise ValueError(f"k must be >= 1 and edge_channels non-empty, got k={k}, {edge_channels}")
        self.k = int(k)
        self.edge_first = nn.Linear(6, edge_channels[0])  # acts on [p_i, p_j - p_i]
        self.edge_rest = nn.ModuleList(
            nn.Linear(c_in, c_out) for c_in, c_out in itertools.pairwise(edge_channels)
        )
        self.proj = nn.Sequential(nn.Linear(edge_channels[-1], proj_channels), nn.LayerNorm(proj_channels))
        self.out = nn.Sequential(nn.Linear(2 * proj_channels, out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim
        # The textbook edge-tensor path instead of the split one: only for tests and the naive timing.
        self.use_reference = False

    @staticmethod
    def _act(x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(x, 0.2)

    def point_features(self, points: torch.Tensor, knn: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 3), (B, N, K) -> (B, N, C) EdgeConv features h_i."""
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points: expected (B, N, 3), got {tuple(points.shape)}")
        if knn is None:
            knn = knn_indices_torch(points, self.k)
        elif knn.shape != (*points.shape[:2], self.k):
            raise ValueError(f"knn: expected {(*points.shape[:2], self.k)}, got {tuple(knn.shape)}")
        w = self.edge_first.weight  # (C, 6)
        w_point, w_offset = w[:, :3], w[:, 3:]
        u = F.linear(points, w_point - w_offset, self.edge_first.bias)  # (B, N, C) per-point term
        v = F.linear(points, w_offset)  # (B, N, C) per-neighbour term
        if not self.edge_rest:
            return self._act(u + neighbour_max(v, knn))
        e = self._act(u.unsqueeze(2) + gather_neighbours(v, knn))  # (B, N, K, C1)
        for layer in self.edge_rest:
            e = self._act(layer(e))
        return e.amax(dim=2)

    def reference_point_features(self, points: torch.Tensor, knn: torch.Tensor) -> torch.Tensor:
        """The textbook form, materialising [p_i, p_j - p_i] (B, N, K, 6): for tests and the naive timing."""
        neighbours = gather_neighbours(points, knn)  # (B, N, K, 3)
        centre = points.unsqueeze(2).expand_as(neighbours)
        e = self._act(self.edge_first(torch.cat([centre, neighbours - centre], dim=-1)))
        for layer in self.edge_rest:
            e = self._act(layer(e))
        return e.amax(dim=2)

    def pool(self, features: torch.Tensor) -> torch.Tensor:
        z = F.relu(self.proj(features))  # (B, N, P)
        return self.out(torch.cat([z.amax(dim=1), z.mean(dim=1)], dim=-1))  # (B, out_dim)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        if self.use_reference:
            knn = obs.get("knn")
            knn = knn_indices_torch(obs["points"], self.k) if knn is None else knn
            return self.pool(self.reference_point_features(obs["points"], knn))
        return self.pool(self.point_features(obs["points"], obs.get("knn")))


class PointNetEncoder(nn.Module):
    """DP3's encoder: per-point MLP 3-64-128-256 with LayerNorm and ReLU, max-pool, linear + LayerNorm."""

    input_key: ClassVar[str] = "points"

    def __init__(self, *, channels: tuple[int, ...] = (64, 128, 256), out_dim: int = 64) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [nn.Linear(c_in, c), nn.LayerNorm(c), nn.ReLU()]
            c_in = c
        self.mlp = nn.Sequential(*layers)
        self.out = nn.Sequential(nn.Linear(c_in, out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        points = obs["points"]
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points: expected (B, N, 3), got {tuple(points.shape)}")
        return self.out(self.mlp(points).amax(dim=1))


class _ResBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, groups: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.norm1 = nn.GroupNorm(groups, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.norm2 = nn.GroupNorm(groups, c_out)
        self.skip = (
            nn.Identity()
            if c_in == c_out and stride == 1
            else nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.GroupNorm(groups, c_out)
            )
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(x)))
        return F.relu(self.norm2(self.conv2(y)) + self.skip(x))


class SpatialSoftmax(nn.Module):
    """robomimic's keypoint pooling: per-channel softmax over the image, expected (x, y) per keypoint."""

    def __init__(self, c_in: int, num_keypoints: int) -> None:
        super().__init__()
        self.keypoints = nn.Conv2d(c_in, num_keypoints, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        logits = self.keypoints(x)  # (B, K, H, W)
        _b, _k, h, w = logits.shape
        attn = logits.flatten(2).softmax(dim=-1)  # (B, K, H*W)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        ex = (attn * grid_x.reshape(1, 1, -1)).sum(-1)
        ey = (attn * grid_y.reshape(1, 1, -1)).sum(-1)
        return torch.cat([ex, ey], dim=-1)  # (B, 2K)


class ImageEncoder(nn.Module):
    """DP-image's CNN, trained from scratch: a small ResNet with GroupNorm (diffusion_policy swaps BatchNorm
    for GroupNorm, which behaves the same with EMA weights and batch 1) and spatial-softmax pooling."""

    input_key: ClassVar[str] = "image"

    def __init__(
        self,
        *,
        channels: tuple[int, ...] = (32, 64, 128),
        num_keypoints: int = 32,
        groups: int = 8,
        out_dim: int = 64,
    ) -> None:
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, channels[0], 5, stride=2, padding=2, bias=False),
            nn.GroupNorm(groups, channels[0]),
            nn.ReLU(),
        )
        blocks = []
        c_in = channels[0]
        for i, c in enumerate(channels):
            blocks.append(_ResBlock(c_in, c, stride=1 if i == 0 else 2, groups=groups))
            c_in = c
        self.blocks = nn.Sequential(*blocks)
        self.pool = SpatialSoftmax(c_in, num_keypoints)
        self.out = nn.Sequential(nn.Linear(2 * num_keypoints, out_dim), nn.LayerNorm(out_dim))
        self.out_dim = out_dim

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        image = obs["image"]
        if image.ndim != 4 or image.shape[1] != 3:
            raise ValueError(f"image: expected (B, 3, H, W), got {tuple(image.shape)}")
        return self.out(self.pool(self.blocks(self.stem(image * 2.0 - 1.0))))


ENCODERS: dict[str, type[nn.Module]] = {
    "edgeconv": EdgeConvEncoder,
    "pointnet": PointNetEncoder,
    "image_cnn": ImageEncoder,
}


class PoseEncoder(nn.Module):
    """End-effector pose (normalised 9-vector) -> feature: DP3's state MLP (Linear, ReLU, Linear)."""

    def __init__(self, *, pose_dim: int = 9, hidden: int = 64, out_dim: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(pose_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))
        self.out_dim = out_dim

    def forward(self, pose: torch.Tensor) -> torch.Tensor:
        return self.net(pose)


class ObservationEncoder(nn.Module):
    """o_t: the cloud (or image) feature fused with the pose feature, for each of the T_o observation steps,
    concatenated. Inputs carry (B, T_o, ...) tensors; output (B, T_o * (d_cloud + d_pose))."""

    def __init__(
        self,
        *,
        encoder: str,
        encoder_kwargs: dict[str, Any],
        n_obs_steps: int,
        pose_dim: int = 9,
        pose_out: int = 64,
    ) -> None:
        super().__init__()
        if encoder not in ENCODERS:
            raise ValueError(f"encoder: expected one of {sorted(ENCODERS)}, got {encoder!r}")
        self.visual = ENCODERS[encoder](**encoder_kwargs)
        self.input_key: str = self.visual.input_key
        self.pose = PoseEncoder(pose_dim=pose_dim, out_dim=pose_out)
        self.n_obs_steps = int(n_obs_steps)
        self.step_dim = self.visual.out_dim + pose_out
        self.out_dim = self.n_obs_steps * self.step_dim

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        pose = obs["pose"]  # (B, T_o, D_pose)
        if pose.ndim != 3 or pose.shape[1] != self.n_obs_steps:
            raise ValueError(f"pose: expected (B, {self.n_obs_steps}, D), got {tuple(pose.shape)}")
        b = pose.shape[0]
        flat = {
            key: value.reshape(b * self.n_obs_steps, *value.shape[2:])
            for key, value in obs.items()
            if key in (self.input_key, "knn")
        }
        visual = self.visual(flat)  # (B*T_o, d_cloud)
        fused = torch.cat([visual, self.pose(pose.reshape(b * self.n_obs_steps, -1))], dim=-1)
        return fused.reshape(b, self.out_dim)
