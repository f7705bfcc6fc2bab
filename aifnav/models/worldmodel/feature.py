"""Feature encoder f (Section III-E eq. EFE_sample, Section IV-F).

CNN (16, 32, 64) k3 s2 p1 on 60×80 RGB, then a 3-layer MLP (1,024 hidden) to ``out_dim`` features.
The extrinsic value is MSE(f(ô), f(o_g)); f is trained (``aifnav.train.feature``) so that this MSE
approximates the odometric distance between the poses of the two images:

    dist(a, b) = sqrt(‖p_a − p_b‖² + (r · wrap(ψ_a − ψ_b))²)   [m],  r = ``heading_m_per_rad``

Heading enters because a view depends on where the camera points as much as on where it is; with
r = 0.5 m/rad turning by 90° counts like moving 0.79 m.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from aifnav.models.worldmodel.config import FeatureConfig


class FeatureEncoder(nn.Module):
    def __init__(self, cfg: FeatureConfig) -> None:
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        c_in = 3
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.SiLU()]
            c_in = c
        self.conv = nn.Sequential(*layers)
        if cfg.pool_hw is None:
            h, w = cfg.image_hw
            for _ in cfg.channels:
                h, w = (h + 1) // 2, (w + 1) // 2
            self.pool: nn.Module = nn.Identity()
        else:
            h, w = cfg.pool_hw
            self.pool = nn.AdaptiveAvgPool2d(cfg.pool_hw)
        self.mlp = nn.Sequential(nn.Linear(c_in * h * w, cfg.hidden), nn.SiLU(),
                                 nn.Linear(cfg.hidden, cfg.hidden), nn.SiLU(),
                                 nn.Linear(cfg.hidden, cfg.out_dim))
        if cfg.distance == "head":
            d, k = cfg.out_dim, cfg.head_hidden
            self.head = nn.Sequential(nn.Linear(3 * d, k), nn.SiLU(), nn.Linear(k, k), nn.SiLU(),
                                      nn.Linear(k, 1), nn.Softplus())

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) in [0, 1] → (B, D)."""
        return self.mlp(self.pool(self.conv(image - 0.5)).flatten(1))

    def distance(self, fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
        """The extrinsic term's distance of two features (…, D) × (…, D) → (…,), as configured
        (``FeatureConfig.distance``): the paper's MSE, the Euclidean norm, or the learned head
        (metres driven from a to b; ``aifnav.train.driven``)."""
        if self.cfg.distance == "head":
            fa, fb = torch.broadcast_tensors(fa, fb)
            return self.head(torch.cat([fa, fb, (fa - fb).abs()], -1)).squeeze(-1)
        if self.cfg.distance == "l2":
            return (fa - fb).pow(2).sum(-1).clamp_min(1e-12).sqrt()
        return feature_mse(fa, fb)


@torch.no_grad()
def frame_features(feature: FeatureEncoder, frames, batch: int = 512,
                   desc: str | None = None) -> np.ndarray:
    """f of every recorded frame, (N, h, w, 3) uint8 → (N, D) float32, in batches (a trainer's
    targets or inputs, computed once); ``desc``: a progress bar's label (none: no bar)."""
    from tqdm import tqdm

    out = []
    for k in tqdm(range(0, len(frames), batch), desc=desc, leave=False, disable=desc is None):
        x = torch.from_numpy(np.array(frames[k:k + batch])).permute(0, 3, 1, 2)
        out.append(feature(x.float().div_(255.0)).numpy())
    return np.concatenate(out).astype(np.float32)


def feature_mse(fa: torch.Tensor, fb: torch.Tensor) -> torch.Tensor:
    """MSE over the feature dimension, (…, D) × (…, D) → (…,): the extrinsic term's distance."""
    return (fa - fb).pow(2).mean(-1)


def odom_distance(oa: np.ndarray, ob: np.ndarray, heading_m_per_rad: float) -> np.ndarray:
    """Pose distance of (…, 3) odometry (x, y, yaw) pairs in metres, heading folded in. (…,)"""
    dxy = np.hypot(oa[..., 0] - ob[..., 0], oa[..., 1] - ob[..., 1])
    dpsi = np.angle(np.exp(1j * (oa[..., 2] - ob[..., 2])))
    return np.sqrt(dxy ** 2 + (heading_m_per_rad * dpsi) ** 2)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation with average ranks for ties (8 candidates of a decision that
    are all blocked share one progress); NaN when either side is constant."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if np.ptp(a) < 1e-12 or np.ptp(b) < 1e-12:
        return float("nan")
    from scipy.stats import rankdata  # here: importing scipy.stats costs ~2.7 s, and every
    # service process imports this module

    return float(np.corrcoef(rankdata(a), rankdata(b))[0, 1])
