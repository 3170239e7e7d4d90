"""The camera's cloud drawn as a small picture: an orthographic view of base-frame points, set up once per recording.

The view looks along the base frame's horizontal axis in which the clouds are thinnest (z up), so a seated
person's arm, seen from the robot's side, runs across the picture; points are shaded by depth, the region the
adaptation used is drawn over them, and the TCP and its target as markers. One RGB array (H, W, 3) uint8 is what
every face shows: the terminal (textual-image, or half-blocks) and the HTML page.
"""

from __future__ import annotations

import numpy as np

BACKGROUND = (18, 20, 28)
FAR, NEAR = np.array([60, 90, 150]), np.array([175, 215, 255])
REGION = (255, 140, 0)
TCP = (80, 230, 120)
TARGET = (240, 80, 200)


def _check_points(points: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected (N, 3), got {p.shape}")
    return p[np.isfinite(p).all(axis=1)]


class CloudView:
    """The view of a recording's clouds, fitted to the points given (e.g. its first and last cloud)."""

    def __init__(self, *clouds: np.ndarray, pad: float = 0.1) -> None:
        pts = np.concatenate([_check_points(c, "cloud") for c in clouds]) if clouds else np.zeros((0, 3))
        if len(pts) == 0:
            pts = np.array([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        extent = hi - lo
        # z is up in the base frame; across the picture goes the wider of x and y, depth the other
        self.h_axis = 0 if extent[0] >= extent[1] else 1
        self.d_axis = 1 - self.h_axis
        self.v_axis = 2
        span = np.maximum(extent, 0.05)
        self.lo = lo - pad * span
        self.hi = hi + pad * span

    def raster(
        self,
        points: np.ndarray | None,
        width_px: int,
        height_px: int,
        *,
        region: np.ndarray | None = None,
        tcp: np.ndarray | None = None,
        target: np.ndarray | None = None,
        dot_px: int = 1,
    ) -> np.ndarray:
        """(height_px, width_px, 3) uint8: the points (N, 3), the region (K, 3) over them, TCP and target (3,);
        each point ``dot_px`` pixels square (the region's one more)."""
        if width_px < 2 or height_px < 2:
            raise ValueError(f"raster: expected at least 2 x 2 pixels, got {width_px} x {height_px}")
        img = np.empty((height_px, width_px, 3), dtype=np.uint8)
        img[:] = BACKGROUND
        h_lo, h_hi = self.lo[self.h_axis], self.hi[self.h_axis]
        v_lo, v_hi = self.lo[self.v_axis], self.hi[self.v_axis]
        # one scale for both axes (a metre is as long across as up), centred
        scale = min((width_px - 1) / (h_hi - h_lo), (height_px - 1) / (v_hi - v_lo))
        off_h = (width_px - 1 - scale * (h_hi - h_lo)) / 2
        off_v = (height_px - 1 - scale * (v_hi - v_lo)) / 2

        def pixels(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            col = np.round(off_h + (p[:, self.h_axis] - h_lo) * scale).astype(np.int64)
            row = np.round(height_px - 1 - off_v - (p[:, self.v_axis] - v_lo) * scale).astype(np.int64)
            inside = (col >= 0) & (col < width_px) & (row >= 0) & (row < height_px)
            return row[inside], col[inside], inside

        if points is not None:
            p = _check_points(points, "points")
            row, col, inside = pixels(p)
            d = p[inside, self.d_axis]
            d_lo, d_hi = self.lo[self.d_axis], self.hi[self.d_axis]
            near = np.clip((d_hi - d) / max(d_hi - d_lo, 1e-9), 0, 1)[:, None]  # nearer the viewer: lighter
            order = np.argsort(-d)  # far first, so near points are drawn over them
            shade = (FAR + (NEAR - FAR) * near).astype(np.uint8)
            for dr in range(dot_px):
                for dc in range(dot_px):
                    img[
                        np.clip(row[order] + dr, 0, height_px - 1), np.clip(col[order] + dc, 0, width_px - 1)
                    ] = shade[order]
        if region is not None and len(region):
            row, col, _ = pixels(_check_points(region, "region"))
            for dr in range(dot_px + 1):  # one pixel larger: the region stands out of the cloud
                for dc in range(dot_px + 1):
                    img[np.clip(row + dr, 0, height_px - 1), np.clip(col + dc, 0, width_px - 1)] = REGION
        for marker, colour in ((target, TARGET), (tcp, TCP)):
            if marker is None or not np.isfinite(marker).all():
                continue
            row, col, inside = pixels(np.asarray(marker, dtype=np.float64).reshape(1, 3))
            if inside.any():
                r, c, a = int(row[0]), int(col[0]), max(dot_px, 1)
                img[max(r - a, 0) : r + a + 1, c] = colour
                img[r, max(c - a, 0) : c + a + 1] = colour
        return img
