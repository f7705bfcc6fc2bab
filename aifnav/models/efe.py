"""EFE combination and selection (eqs. EFE_sample, precision; Section III-E, IV-F).

G(a_t) ≈ −(1/MN) Σ_ij { KL[q(s^l | d^l, ô) ‖ p(s^l | d^l)] − (1/σ²) MSE(f(ô), f(o_g)) }, averaged
over the T_F imagined steps; the world model returns the two terms already averaged over the M × N
samples, per step. The precision 1/σ² = 0.08 + 2.92 / (1 + exp(−0.6 (n − 10))) grows with the
inference iteration n (incremented every T_a steps), so epistemic value dominates early and
extrinsic value late. Shared by the selector and the CEM baseline.

Beyond the paper (an option of the world model, ``aifnav/models/worldmodel/bump.py``): a second
modality, the bump, with its own preference. Its term, the expected surprise under that
preference, is added to G as it is (it is an extrinsic term, but the precision above belongs to
the Gaussian preference over f). Without it G is the paper's two-term EFE.
"""

from __future__ import annotations

import math

import numpy as np

from aifnav.presets import T_A

MODES = ("full", "only-extrinsic", "only-epistemic")
PREC_MIN, PREC_MAX, PREC_SLOPE, PREC_MID = 0.08, 3.0, 0.6, 10.0


def iteration(decisions: int, t_a: int) -> float:
    """The inference iteration n of the precision schedule after ``decisions`` plans of ``t_a``
    steps each: the paper increments n every T_a = 32 steps, so a selector that replans sooner
    (``--execute``) keeps the schedule's pace in steps, not in decisions."""
    return decisions * t_a / T_A


def precision(n: int | float) -> float:
    """1/σ² at inference iteration n (eq. precision)."""
    z = -PREC_SLOPE * (float(n) - PREC_MID)
    # exp overflows for very negative n; the limit is then PREC_MIN.
    return PREC_MIN + (PREC_MAX - PREC_MIN) / (1.0 + math.exp(z)) if z < 700 else PREC_MIN


def combine(epistemic: np.ndarray, extrinsic: np.ndarray, n: int, mode: str = "full",
            bump: np.ndarray | None = None) -> np.ndarray:
    """epistemic, extrinsic (C, T) → G (C,); lower is better.

    ``full``: −mean_τ epistemic + (1/σ²) mean_τ extrinsic (eq. EFE_sample);
    ``only-extrinsic``: the extrinsic term alone (the paper's "Only Extrinsic" ablation);
    ``only-epistemic``: the epistemic term alone.
    ``bump`` (C, T), when given: + mean_τ bump in the modes with extrinsic value.
    """
    ep = np.asarray(epistemic, np.float64)
    ex = np.asarray(extrinsic, np.float64)
    if ep.ndim != 2 or ep.shape != ex.shape:
        raise ValueError(f"epistemic and extrinsic must both be (C, T), got {ep.shape} and "
                         f"{ex.shape}")
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    epistemic_value = ep.mean(1)
    extrinsic_term = precision(n) * ex.mean(1)
    if mode == "full":
        g = -epistemic_value + extrinsic_term
    elif mode == "only-extrinsic":
        g = extrinsic_term
    else:
        g = -epistemic_value
    if bump is not None and mode != "only-epistemic":
        b = np.asarray(bump, np.float64)
        if b.shape != ep.shape:
            raise ValueError(f"bump must be (C, T) like epistemic {ep.shape}, got {b.shape}")
        g = g + b.mean(1)
    return g.astype(np.float32)


def select(G: np.ndarray) -> int:
    """argmin_a G(a); NaN counts as worst. Raises on an empty or all-NaN G."""
    g = np.asarray(G, np.float64).reshape(-1)
    if g.size == 0 or np.isnan(g).all():
        raise ValueError(f"G must hold at least one finite value, got {g.tolist()}")
    return int(np.argmin(np.where(np.isnan(g), np.inf, g)))
