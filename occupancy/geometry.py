"""The surveillance region S, the restricted area S_R and its boundary S_Rb, and the depth camera.

S is a cylinder of bins in the frame M over H (paper section V-A): rho in [0, rho_max) in rings of
d_rho, psi in [-pi, pi) in sectors of d_psi (psi measured from X_H towards Y_H), z in [z_min, z_max)
in layers of d_z. H is z-down, so negative z is above the vehicle. The map is a float32 array
shaped (n_rho, n_psi, n_z); bin (i, j, k) has its centre at rho = (i + 0.5) d_rho,
psi = -pi + (j + 0.5) d_psi, z = z_min + (k + 0.5) d_z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Region:
    """S and S_R (paper defaults: 30 x 60 x 30 bins; S_R rho < 0.5 m, z in [-0.3, 0.2] m)."""

    rho_max_m: float = 3.0
    d_rho_m: float = 0.1
    n_psi: int = 120
    z_min_m: float = -1.5
    z_max_m: float = 1.5
    d_z_m: float = 0.1
    restricted_rho_m: float = 0.5
    restricted_z_min_m: float = -0.3
    restricted_z_max_m: float = 0.2
    boundary_width_m: float = 0.1
    """S_Rb: the outer ring of S_R this wide (between the solid and dashed red lines of Fig. 5)."""

    def __post_init__(self) -> None:
        for name in ("rho_max_m", "d_rho_m", "d_z_m", "restricted_rho_m", "boundary_width_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if self.n_psi < 4 or self.z_max_m <= self.z_min_m:
            raise ValueError("need at least 4 sectors and z_max_m > z_min_m")
        if self.restricted_rho_m > self.rho_max_m or not (
                self.z_min_m <= self.restricted_z_min_m < self.restricted_z_max_m <= self.z_max_m):
            raise ValueError("S_R must lie inside S")

    @property
    def n_rho(self) -> int:
        return round(self.rho_max_m / self.d_rho_m)

    @property
    def n_z(self) -> int:
        return round((self.z_max_m - self.z_min_m) / self.d_z_m)

    @property
    def d_psi_rad(self) -> float:
        return 2.0 * math.pi / self.n_psi

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.n_rho, self.n_psi, self.n_z

    def rho_centres(self) -> np.ndarray:
        return (np.arange(self.n_rho) + 0.5) * self.d_rho_m

    def psi_centres(self) -> np.ndarray:
        return -math.pi + (np.arange(self.n_psi) + 0.5) * self.d_psi_rad

    def z_centres(self) -> np.ndarray:
        return self.z_min_m + (np.arange(self.n_z) + 0.5) * self.d_z_m

    def centres_h(self) -> np.ndarray:
        """(n_rho, n_psi, n_z, 3) bin centres in H."""
        rho, psi, z = np.meshgrid(self.rho_centres(), self.psi_centres(), self.z_centres(), indexing="ij")
        return np.stack([rho * np.cos(psi), rho * np.sin(psi), z], axis=-1)

    def index_of(self, p_h: np.ndarray) -> tuple[int, int, int] | None:
        """The bin holding point p_h (H), or None outside S."""
        rho = math.hypot(p_h[0], p_h[1])
        k = math.floor((p_h[2] - self.z_min_m) / self.d_z_m)
        if rho >= self.rho_max_m or not 0 <= k < self.n_z:
            return None
        j = math.floor((math.atan2(p_h[1], p_h[0]) + math.pi) / self.d_psi_rad) % self.n_psi
        return int(rho / self.d_rho_m), int(j), int(k)


@dataclass(frozen=True, slots=True)
class DepthCamera:
    """Pinhole intrinsics and the mounting of C in Q. Xtion defaults at 320 x 240 (facts.md).

    C: x right, y down, z along the optical axis. `R_q_c` maps C vectors into Q; the default is a
    camera looking forward (Z_C = X_Q, X_C = Y_Q, Y_C = Z_Q), level.
    """

    width: int = 320
    height: int = 240
    fx: float = 287.9
    fy: float = 287.9
    cx: float = 159.5
    cy: float = 119.5
    p_q_c_m: tuple[float, float, float] = (0.12, 0.0, 0.0)
    R_q_c: tuple[tuple[float, float, float], ...] = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    range_min_m: float = 0.5
    range_max_m: float = 3.5

    @staticmethod
    def xtion(width: int = 320) -> DepthCamera:
        scale = width / 640.0
        return DepthCamera(width=width, height=round(480 * scale), fx=575.8 * scale, fy=575.8 * scale,
                           cx=319.5 * scale, cy=239.5 * scale)

    def rays_c(self) -> np.ndarray:
        """(height, width, 3) float32: for each pixel the point at unit depth (z = 1) in C."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u, dtype=float)],
                        axis=-1).astype(np.float32)

    def pose_h(self, roll: float, pitch: float) -> tuple[np.ndarray, np.ndarray]:
        """(R_h_c, p_h_c): the camera's rotation into H and its position in H, for the given tilt."""
        from filters.frames import R_h_from_q

        R_h_q = R_h_from_q(roll, pitch)
        R_q_c = np.asarray(self.R_q_c)
        return R_h_q @ R_q_c, R_h_q @ np.asarray(self.p_q_c_m)
