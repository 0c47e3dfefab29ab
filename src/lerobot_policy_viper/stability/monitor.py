"""A runtime stability monitor for `ViperPolicy`: flags when V_N keeps growing.

    monitor = StabilityMonitor(policy.config, patience=5)
    policy.monitor = monitor          # off (None) by default: nothing is computed then
    ... policy.select_action(batch) ...
    if monitor.alarm: ...             # V_N grew over `patience` consecutive re-plans

Without a reference trajectory the monitor measures each plan against the previous plan shifted
by mu steps (plan consistency: V_N of the new prediction, with the old prediction as reference);
with `reference` (a callable giving the reference dict for the current plan, in the model's
normalised space) it measures the true V_N of the analysis.
"""

from collections.abc import Callable

import numpy as np
import torch

from ..configuration_viper import ViperConfig
from .lyapunov import stage_cost_sequence, value_function


class StabilityMonitor:
    def __init__(self, config: ViperConfig, patience: int = 5,
                 reference: Callable[[], dict[str, torch.Tensor]] | None = None):
        if patience < 1:
            raise ValueError(f"patience must be >= 1, got {patience}.")
        self.config, self.patience, self.reference = config, patience, reference
        self.reset()

    def reset(self) -> None:
        self.values: list[np.ndarray] = []
        self._previous: dict[str, torch.Tensor] | None = None
        self._rising = None

    def update(self, plan: dict[str, torch.Tensor], state_history: torch.Tensor | None = None,
               step: int | None = None) -> None:
        """One re-plan (the window and step the policy passes are not read here)."""
        ref = self.reference() if self.reference is not None else self._shifted(self._previous)
        self._previous = plan
        if ref is None:
            return
        horizon = self.config.horizon - (0 if self.reference is not None else self.config.n_action_steps)
        pred = {k: v[:, :horizon] for k, v in plan.items() if k in ("action", "state")}
        ref = {k: v[:, :horizon] for k, v in ref.items() if k in pred}
        v_n = value_function(stage_cost_sequence(pred, ref, self.config))  # (B,)
        if self.values:
            rising = v_n > self.values[-1]
            self._rising = np.where(rising, (self._rising if self._rising is not None else 0) + 1, 0)
        self.values.append(v_n)

    def _shifted(self, previous):
        if previous is None:
            return None
        mu = self.config.n_action_steps
        return {k: previous[k][:, mu:] for k in ("action", "state") if k in previous}

    @property
    def alarm(self) -> bool:
        """True while V_N has grown over the last `patience` re-plans (any env of the batch)."""
        return self._rising is not None and bool((self._rising >= self.patience).any())

    @property
    def alarms(self) -> np.ndarray:
        """Per batch element: has V_N grown over the last `patience` re-plans."""
        if self._rising is None:
            return np.zeros(0, dtype=bool)
        return self._rising >= self.patience
