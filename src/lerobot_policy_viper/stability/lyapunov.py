"""The Lyapunov quantities of the paper's stability analysis (§III-D), as pure functions.

At every re-planning step n the model predicts x_hat(n+1..n+N) and u(0..N-1). Against a reference
trajectory (x_ref, u_ref) the stage cost of prediction step k is

    l(n+k) = w1 * mean|x_hat(k) - x_ref(n+k)|_1 + lambda * mean|u(k) - u_ref(n+k)|_1  (+ w2 * image term)

(eq. 4-6, the very d_X and d_U of the training loss), and

    V_N(n) = sum_k l(n+k)                                   (eq. 8, on the predicted optimal sequence)
    eq. 10 holds at n  iff  V_N(n) - V_N(n+1) >= alpha * l(n)   with l(n) the k = 0 stage cost
    alpha(n) = (V_N(n) - V_N(n+1)) / l(n)                    (Gruene & Pannek's a-posteriori estimate)

Here n runs over re-planning steps; with mu > 1, "n+1" is the next re-plan.
"""

from dataclasses import dataclass

import numpy as np
import torch

from ..configuration_viper import ViperConfig
from ..modeling_viper import cost_terms, stage_costs


def stage_cost_sequence(pred: dict[str, torch.Tensor], ref: dict[str, torch.Tensor], config: ViperConfig) -> np.ndarray:
    """l(n+k) for k = 0..N-1, shape (B, N), from predictions and references in the model's space."""
    with torch.no_grad():
        return stage_costs(cost_terms(pred, ref, config), config).cpu().numpy()


def value_function(costs: np.ndarray) -> np.ndarray:
    """V_N = sum over the horizon of the stage costs (eq. 8); costs (..., N) -> (...)."""
    return np.asarray(costs).sum(-1)


def alpha_estimates(v: np.ndarray, l0: np.ndarray) -> np.ndarray:
    """alpha(n) = (V_N(n) - V_N(n+1)) / l(n) for n = 0..len(v)-2 (NaN where l(n) = 0)."""
    v, l0 = np.asarray(v, dtype=float), np.asarray(l0, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(l0[:-1] > 0, (v[:-1] - v[1:]) / l0[:-1], np.nan)


def decrease_holds(v: np.ndarray, l0: np.ndarray, alpha: float) -> np.ndarray:
    """Whether eq. 10, V_N(n) >= alpha * l(n) + V_N(n+1), holds for n = 0..len(v)-2."""
    if not 0 < alpha <= 1:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}.")
    v, l0 = np.asarray(v, dtype=float), np.asarray(l0, dtype=float)
    return v[:-1] >= alpha * l0[:-1] + v[1:]


@dataclass
class Perturbed:
    """V_N after one perturbation applied at re-plan index `at` (segment up to the next one)."""

    at: int
    v_before: float
    v_peak: float  # max of V_N over the `window` re-plans after the perturbation
    v_min_after: float  # min of V_N from the peak to the end of the segment
    decrease: float  # v_peak - v_min_after
    monotone_steps: int  # re-plans of uninterrupted decrease right after the peak
    reentry_steps: int | None  # re-plans from the perturbation until V_N is back in the bounded region


def perturbation_summary(v: np.ndarray, at: int, end: int, band: float, window: int) -> Perturbed:
    """Bounded region after a perturbation: V_N <= (1 + band) * V_N just before it, i.e. back to
    the level the closed loop had before it was disturbed."""
    v_before = float(v[max(at - 1, 0)])
    peak = at + int(np.argmax(v[at : min(end, at + window)]))
    after = v[peak:end]
    drops = np.diff(after) < 0
    monotone = int(np.argmin(drops)) if not drops.all() else len(drops)
    inside = np.nonzero(after <= (1 + band) * v_before)[0]
    return Perturbed(at=at, v_before=v_before, v_peak=float(v[peak]), v_min_after=float(after.min()),
                     decrease=float(v[peak] - after.min()), monotone_steps=monotone,
                     reentry_steps=int(peak - at + inside[0]) if inside.size else None)
