"""The Lyapunov quantities of the paper's stability analysis (§III-D), as pure functions.

At every re-planning step n the model predicts x_hat(n+1..n+N) and u(0..N-1). Against a reference
trajectory (x_ref, u_ref) the stage cost of prediction step k is

    l(n+k) = w1 * mean|x_hat(k) - x_ref(n+k)|_1 + lambda * mean|u(k) - u_ref(n+k)|_1  (+ w2 N/M * image term)

(eq. 4-6, the very d_X and d_U of the training loss, weighted so that V_N = N * J_N), and

    V_N(n) = sum_k l(n+k)                                         (eq. 8, on the predicted sequence)
    eq. 10 holds at n  iff  V_N(n) - V_N(n+mu) >= alpha * L_mu(n),  L_mu(n) = sum_{k<mu} l(n+k)
    alpha(n) = (V_N(n) - V_N(n+mu)) / L_mu(n)                     (Gruene & Pannek's a-posteriori estimate)

n runs over re-planning steps, mu steps apart (mu = n_action_steps): between two re-plans the
closed loop executes the first mu planned actions, so the decrease of V_N is compared with the
cost of those mu stages (for mu = 1 this is l(n) itself, the paper's eq. 10).

Which predicted state a stage pairs with u(k) is a choice (`PAIRINGS`): "nmpc" (default, the
reading of Gruene and Pannek that the paper builds on: x_hat(0) = x(n) is the measured state and
the model's predictions fill k = 1..N-1, so l(n) = w1 |x(n) - x_ref(n)| + lambda |u(0) - u_ref(n)|),
or "shifted" (the predicted x_hat(n+k+1) with u(k), both as the training loss pairs them).
"""

from dataclasses import dataclass

import numpy as np
import torch

from ..configuration_viper import ViperConfig
from ..modeling_viper import cost_terms, stage_costs


PAIRINGS = ("nmpc", "shifted")


def first_stages(costs: np.ndarray, mu: int) -> np.ndarray:
    """L_mu(n) = sum of the first mu stage costs of each re-plan; costs (R, N) -> (R,)."""
    if mu < 1:
        raise ValueError(f"mu must be >= 1, got {mu}.")
    return np.asarray(costs)[:, :mu].sum(-1)


def stage_cost_sequence(pred: dict[str, torch.Tensor], ref: dict[str, torch.Tensor], config: ViperConfig) -> np.ndarray:
    """l(n+k) for k = 0..N-1, shape (B, N), from predictions and references in the model's space."""
    with torch.no_grad():
        return stage_costs(cost_terms(pred, ref, config), config).cpu().numpy()


def value_function(costs: np.ndarray) -> np.ndarray:
    """V_N = sum over the horizon of the stage costs (eq. 8); costs (..., N) -> (...)."""
    return np.asarray(costs).sum(-1)


def alpha_estimates(v: np.ndarray, l0: np.ndarray) -> np.ndarray:
    """alpha(n) = (V_N(n) - V_N(n+mu)) / L_mu(n) for re-plans n = 0..len(v)-2 (NaN where L_mu = 0);
    `v` holds V_N at consecutive re-plans and `l0` their L_mu (`first_stages`)."""
    v, l0 = np.asarray(v, dtype=float), np.asarray(l0, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(l0[:-1] > 0, (v[:-1] - v[1:]) / l0[:-1], np.nan)


def decrease_holds(v: np.ndarray, l0: np.ndarray, alpha: float) -> np.ndarray:
    """Whether eq. 10, V_N(n) >= alpha * L_mu(n) + V_N(n+mu), holds for re-plans n = 0..len(v)-2."""
    if not 0 < alpha <= 1:
        raise ValueError(f"alpha must be in (0, 1], got {alpha}.")
    v, l0 = np.asarray(v, dtype=float), np.asarray(l0, dtype=float)
    return v[:-1] >= alpha * l0[:-1] + v[1:]


@dataclass
class Perturbed:
    """V_N after one perturbation applied at re-plan index `at` (segment up to the next one)."""

    at: int
    peak: int  # re-plan index of the peak
    v_before: float
    v_peak: float  # max of V_N over the `window` re-plans after the perturbation
    v_min_after: float  # min of V_N from the peak to the end of the segment
    decrease: float  # v_peak - v_min_after
    monotone_steps: int  # re-plans of uninterrupted decrease right after the peak
    left_region: bool  # the peak is outside the bounded region (else V_N never left it in the window)
    reentry_steps: int | None  # re-plans from the perturbation until V_N is back in the bounded region
    # (0 if it never left it; None if it left and did not come back before the segment's end)


def segments(starts: list[int], length: int) -> list[int]:
    """End (exclusive) of each perturbation's interval: the first later perturbation's start, or
    `length`. Order-free; perturbations that start at the same re-plan share one interval."""
    return [min([s for s in starts if s > start], default=length) for start in starts]


def perturbation_summary(v: np.ndarray, at: int, end: int, band: float, window: int) -> Perturbed:
    """Bounded region after a perturbation: V_N <= (1 + band) * V_N just before it, i.e. back to
    the level the closed loop had before it was disturbed. V_N left it iff its peak over the
    `window` re-plans after the perturbation is outside; re-entry is the first re-plan after the
    peak that is inside again."""
    v_before = float(v[max(at - 1, 0)])
    peak = at + int(np.argmax(v[at : min(end, at + window)]))
    after = v[peak:end]
    drops = np.diff(after) < 0
    monotone = int(np.argmin(drops)) if not drops.all() else len(drops)
    bound = (1 + band) * v_before
    left = bool(v[peak] > bound)
    inside = np.nonzero(after <= bound)[0]
    reentry = (int(peak - at + inside[0]) if inside.size else None) if left else 0
    return Perturbed(at=at, peak=peak, v_before=v_before, v_peak=float(v[peak]), v_min_after=float(after.min()),
                     decrease=float(v[peak] - after.min()), monotone_steps=monotone, left_region=left,
                     reentry_steps=reentry)
