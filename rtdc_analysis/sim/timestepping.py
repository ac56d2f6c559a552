"""Time-stepping formulas of the passage (pure functions; seed §3.2.3).

Variable-step BDF2 (second order, strongly damping the stiff shape-relaxation
modes): the cell-surface velocity of (3.14) and Ṡ_iso of (3.7) use the same
formula ẏⁿ⁺¹ ≈ a₀yⁿ⁺¹ + a₁yⁿ + a₂yⁿ⁻¹; the local error is estimated from the
difference between the corrector and the quadratic extrapolation of the last
three states (Milne's device, exact constants for variable steps).
"""
from __future__ import annotations

import numpy as np

__all__ = ["bdf2_coefficients", "extrapolation_weights", "bdf2_error_factor", "inflow_ramp"]


def bdf2_coefficients(dt_s: float, dt_previous_s: float) -> tuple:
    """(a₀, a₁, a₂) of variable-step BDF2: ẏⁿ⁺¹ ≈ a₀yⁿ⁺¹ + a₁yⁿ + a₂yⁿ⁻¹ [1/s]."""
    if not (dt_s > 0 and dt_previous_s > 0):
        raise ValueError(f"time steps must be positive, got {dt_s!r}, {dt_previous_s!r}")
    w = dt_s / dt_previous_s
    return ((1.0 + 2.0 * w) / (dt_s * (1.0 + w)), -(1.0 + w) / dt_s, w * w / (dt_s * (1.0 + w)))


def extrapolation_weights(dt_s: float, dt_previous_s: float, dt_before_s: float) -> np.ndarray:
    """Weights (c₀, c₁, c₂) of the quadratic through tₙ, tₙ₋₁, tₙ₋₂ evaluated at tₙ₊₁ = tₙ + Δt."""
    t = np.array([0.0, -dt_previous_s, -dt_previous_s - dt_before_s])
    T = dt_s
    w = np.empty(3)
    for i in range(3):
        others = [t[j] for j in range(3) if j != i]
        w[i] = np.prod([(T - o) / (t[i] - o) for o in others])
    return w


def bdf2_error_factor(dt_s: float, dt_previous_s: float, dt_before_s: float) -> float:
    """LTE(BDF2) / |y_corrector − y_predictor| for the quadratic predictor (2/11 at constant steps).

    With Taylor expansion about tₙ₊₁: the corrector's local error is
    −τ/a₀ · y''' with τ = −(a₁Δt³ + a₂(Δt + Δtₙ)³)/6, the predictor's is
    −Δt(Δt + Δtₙ)(Δt + Δtₙ + Δtₙ₋₁)/6 · y'''.
    """
    a0, a1, a2 = bdf2_coefficients(dt_s, dt_previous_s)
    h, hp, hpp = dt_s, dt_previous_s, dt_before_s
    tau = -(a1 * h**3 + a2 * (h + hp) ** 3) / 6.0
    e_corr = -tau / a0
    e_pred = h * (h + hp) * (h + hp + hpp) / 6.0
    return abs(e_corr) / abs(e_corr + e_pred)


def inflow_ramp(t_s, ramp_time_s: float):
    """Smooth (C¹) ramp 0 → 1 of the inflow over ``ramp_time_s``: sin²(πt/(2T)) (seed §3.2.3)."""
    t = np.asarray(t_s, dtype=float)
    if ramp_time_s <= 0:
        return np.ones_like(t)
    s = np.clip(t / ramp_time_s, 0.0, 1.0)
    return np.sin(0.5 * np.pi * s) ** 2
