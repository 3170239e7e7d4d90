"""The one normaliser: a per-dimension affine map fitted on demonstrations (actions, end-effector poses),
saved inside every checkpoint so run time undoes exactly what training did.
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np

ArrayT = TypeVar("ArrayT")

MODES = ("limits", "gaussian")


class LinearNormalizer:
    """y = x * scale + offset per dimension of the last axis.

    ``limits`` maps each dimension's [min, max] to [-1, 1] (diffusion_policy's default, which keeps
    clipped DDIM samples inside the data's range); a dimension whose range is below ``range_eps`` is only
    centred, so a constant column does not explode. ``gaussian`` maps to zero mean and unit deviation.
    """

    def __init__(self, scale: np.ndarray, offset: np.ndarray, mode: str = "limits") -> None:
        scale = np.asarray(scale, dtype=np.float32).reshape(-1)
        offset = np.asarray(offset, dtype=np.float32).reshape(-1)
        if scale.shape != offset.shape:
            raise ValueError(f"scale {scale.shape} and offset {offset.shape} differ")
        if not np.all(np.isfinite(scale)) or np.any(scale == 0):
            raise ValueError("scale: expected finite, non-zero values")
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        self.scale, self.offset, self.mode = scale, offset, mode

    @property
    def dim(self) -> int:
        return int(self.scale.shape[0])

    @classmethod
    def fit(cls, data: np.ndarray, mode: str = "limits", range_eps: float = 1e-4) -> LinearNormalizer:
        """Fit on (M, D) samples (any leading axes are flattened)."""
        data = np.asarray(data, dtype=np.float64)
        if data.ndim < 2 or data.shape[0] == 0:
            raise ValueError(f"data: expected (M, D) with M >= 1, got {data.shape}")
        data = data.reshape(-1, data.shape[-1])
        if mode == "limits":
            lo, hi = data.min(axis=0), data.max(axis=0)
            span = hi - lo
            small = span < range_eps
            scale = np.where(small, 1.0, 2.0 / np.where(small, 1.0, span))
            offset = np.where(small, -(lo + hi) / 2.0, -1.0 - lo * scale)
        elif mode == "gaussian":
            mean, std = data.mean(axis=0), data.std(axis=0)
            std = np.where(std < range_eps, 1.0, std)
            scale, offset = 1.0 / std, -mean / std
        else:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        return cls(scale, offset, mode)

    def _check(self, x: Any) -> None:
        if x.shape[-1] != self.dim:
            raise ValueError(f"expected (..., {self.dim}), got {tuple(x.shape)}")

    def _params(self, x: Any) -> tuple[Any, Any]:
        if isinstance(x, np.ndarray):
            return self.scale.astype(x.dtype), self.offset.astype(x.dtype)
        import torch

        return (
            torch.as_tensor(self.scale, dtype=x.dtype, device=x.device),
            torch.as_tensor(self.offset, dtype=x.dtype, device=x.device),
        )

    def normalize(self, x: ArrayT) -> ArrayT:
        """numpy or torch, shape (..., D), dtype preserved."""
        self._check(x)
        scale, offset = self._params(x)
        return x * scale + offset

    def unnormalize(self, y: ArrayT) -> ArrayT:
        self._check(y)
        scale, offset = self._params(y)
        return (y - offset) / scale

    def state_dict(self) -> dict[str, Any]:
        # Plain lists: a checkpoint loads with torch.load(weights_only=True).
        return {"scale": self.scale.tolist(), "offset": self.offset.tolist(), "mode": self.mode}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> LinearNormalizer:
        return cls(np.asarray(state["scale"]), np.asarray(state["offset"]), state["mode"])


def normalizers_state(normalizers: dict[str, LinearNormalizer]) -> dict[str, Any]:
    return {name: n.state_dict() for name, n in normalizers.items()}


def normalizers_from_state(state: dict[str, Any]) -> dict[str, LinearNormalizer]:
    return {name: LinearNormalizer.from_state_dict(s) for name, s in state.items()}
