"""A runtime failure monitor for `ViperPolicy`: signals from the model's own predictions at every
re-plan, one small calibrated combination of them, and an alarm a robot's loop can read.

    monitor = FailureMonitor.load("failure_monitor.json")   # fitted by `fit_combination`
    policy.monitor = monitor                                # off (None) by default
    ... policy.select_action(batch) ...
    if monitor.alarm: ...                                   # a flag per environment of the batch

Signals, each per environment of the batch, in the model's normalised space (`SIGNALS`):

- `state_error`: mean |x_pred - x| between the proprio states the last `k` plans predicted for
  the steps that have come since and the states that came (the plan's own forecast error);
- `plan_disagreement`: mean |u_t[j] - u_s[j + t - s]| between this plan's actions and the
  previous plan's for the same steps (s the previous re-plan's step);
- `v_n`: V_N of this plan against the previous one shifted to this step (eq. 8 with the previous
  plan as reference; `StabilityMonitor`'s quantity);
- `action_excess`: how far this plan's first actions lie outside the demonstrations' action range
  (normalised units beyond [low, high], summed over dimensions);
- `elapsed`: the control step / `episode_steps` (what "still running at step T" measures).

The combination is a logistic regression over the signals' running means and maxima (causal:
each uses only re-plans up to now), fitted on episodes of training seeds (`fit_combination`);
its threshold is set so that a given fraction of the training seeds' successful episodes raise
an alarm. The monitor raises `alarm` from the first re-plan whose score exceeds it, and logs one
line per environment when it does.
"""

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..configuration_viper import ViperConfig
from .lyapunov import stage_cost_sequence, value_function

SIGNALS = ("state_error", "plan_disagreement", "v_n", "action_excess", "elapsed")


def features(history: np.ndarray) -> np.ndarray:
    """(R, S) signals of an episode's re-plans so far -> (R, 2S + 1) causal features: each signal's
    running mean and running maximum up to that re-plan, and a constant."""
    history = np.nan_to_num(np.asarray(history, dtype=float))
    count = np.arange(1, len(history) + 1)[:, None]
    mean, peak = np.cumsum(history, 0) / count, np.maximum.accumulate(history, 0)
    return np.concatenate([mean, peak, np.ones((len(history), 1))], axis=1)


@dataclass
class Combination:
    """Logistic regression weights over `features`, with the standardisation fitted beside them."""

    weights: list[float]
    center: list[float]
    scale: list[float]
    threshold: float
    false_alarm_target: float
    signals: tuple[str, ...] = SIGNALS
    fitted_on: dict = field(default_factory=dict)

    def score(self, feats: np.ndarray) -> np.ndarray:
        z = (np.asarray(feats) - np.asarray(self.center)) / np.asarray(self.scale)
        return 1.0 / (1.0 + np.exp(-z @ np.asarray(self.weights)))

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=1))

    @classmethod
    def load(cls, path: Path) -> "Combination":
        data = json.loads(Path(path).read_text())
        data["signals"] = tuple(data["signals"])
        if data["signals"] != SIGNALS:
            raise ValueError(f"{path}: fitted on signals {data['signals']}, this monitor computes {SIGNALS}.")
        return cls(**data)


def fit_combination(episodes: list[dict], false_alarm_target: float = 0.1, l2: float = 1e-2,
                    steps: int = 500) -> Combination:
    """Fit the combination on training episodes: each a dict with "signals" (R, S) and "failed".

    Every re-plan of an episode is one example labelled with the episode's outcome, weighted so
    that each episode counts once; the threshold is the (1 - false_alarm_target) quantile of the
    successful episodes' highest score, so that about that fraction of them raise an alarm."""
    if not any(e["failed"] for e in episodes) or all(e["failed"] for e in episodes):
        raise ValueError("fit_combination needs failed and successful episodes.")
    feats = [features(e["signals"]) for e in episodes]
    x = np.concatenate(feats)
    y = np.concatenate([np.full(len(f), float(e["failed"])) for f, e in zip(feats, episodes, strict=True)])
    w = np.concatenate([np.full(len(f), 1.0 / len(f)) for f in feats])
    center, scale = x.mean(0), x.std(0)
    center[-1], scale[-1] = 0.0, 1.0  # the constant stays a constant
    scale[scale == 0] = 1.0
    z = torch.tensor((x - center) / scale)
    target, weight = torch.tensor(y), torch.tensor(w / w.sum())
    # class balance: failures and successes weigh the same in the loss
    weight = torch.where(target > 0, weight / weight[target > 0].sum(), weight / weight[target == 0].sum())
    theta = torch.zeros(z.shape[1], dtype=torch.float64, requires_grad=True)
    opt = torch.optim.LBFGS([theta], max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = (weight * torch.nn.functional.binary_cross_entropy_with_logits(z @ theta, target, reduction="none")).sum()
        loss = loss + l2 * theta[:-1].square().sum()
        loss.backward()
        return loss

    opt.step(closure)
    combo = Combination(theta.detach().tolist(), center.tolist(), scale.tolist(), 0.0, false_alarm_target,
                        fitted_on={"episodes": len(episodes), "failed": int(sum(e["failed"] for e in episodes))})
    peaks = [combo.score(f).max() for f, e in zip(feats, episodes, strict=True) if not e["failed"]]
    combo.threshold = float(np.quantile(peaks, 1.0 - false_alarm_target))
    return combo


class FailureMonitor:
    """The signals at every re-plan, and with a `Combination`, its score and alarm.

    Args:
        config: the policy's config (horizon, mu, the cost weights of V_N).
        action_low, action_high: the demonstrations' action range in normalised units (A,), from
            the dataset statistics (`action_range`); None leaves `action_excess` at 0.
        combination: the fitted combination (None: signals only, no alarm).
        k: how many past plans the state forecast error reads.
        episode_steps: the step limit `elapsed` divides by.
    """

    def __init__(self, config: ViperConfig, action_low=None, action_high=None, combination: Combination | None = None,
                 k: int = 5, episode_steps: int = 400):
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}.")
        self.config, self.combination, self.k, self.episode_steps = config, combination, k, episode_steps
        self.low = None if action_low is None else torch.as_tensor(action_low, dtype=torch.float32)
        self.high = None if action_high is None else torch.as_tensor(action_high, dtype=torch.float32)
        self.reset()

    def reset(self) -> None:
        self.step = -1
        self.signals: list[np.ndarray] = []  # (B, S) per re-plan
        self.plan_steps: list[int] = []  # the control step of each re-plan
        self.scores: list[np.ndarray] = []
        self._plans: list[tuple[int, dict[str, torch.Tensor]]] = []
        self.alarm_step: np.ndarray | None = None

    @property
    def alarm(self) -> np.ndarray | bool:
        """Per environment: whether the alarm has been raised in this episode (False before any plan)."""
        return False if self.alarm_step is None else self.alarm_step >= 0

    def update(self, plan: dict[str, torch.Tensor], state_history: torch.Tensor | None = None,
               step: int | None = None) -> None:
        """One re-plan at control step `step` (default: mu steps after the last) with the (B, H, S)
        proprio window the model read (its last row is the current state)."""
        if step is None:  # the first plan at step 0, then one every mu steps
            step = 0 if not self.signals else self.step + self.config.n_action_steps
        self.step = step
        b = plan["action"].shape[0]
        row = np.zeros((b, len(SIGNALS)))
        row[:, SIGNALS.index("elapsed")] = self.step / self.episode_steps
        if state_history is not None and "state" in plan:
            row[:, SIGNALS.index("state_error")] = self._state_error(state_history)
        if self._plans:
            row[:, SIGNALS.index("plan_disagreement")], row[:, SIGNALS.index("v_n")] = self._against_previous(plan)
        row[:, SIGNALS.index("action_excess")] = self._action_excess(plan["action"])
        self._plans = [*self._plans[-(self.k - 1):], (self.step, plan)] if self.k > 1 else [(self.step, plan)]
        self.signals.append(row)
        self.plan_steps.append(int(step))
        if self.combination is not None:
            self._score(b)

    def _state_error(self, state_history: torch.Tensor) -> np.ndarray:
        errors = []
        for s, past in self._plans:
            d = self.step - s  # past["state"][:, j] predicts step s + 1 + j
            n = min(d, past["state"].shape[1], state_history.shape[1])
            if n <= 0:
                continue
            real = state_history[:, -d:][:, :n] if d <= state_history.shape[1] else None
            if real is None:
                continue
            errors.append((past["state"][:, :n] - real).abs().mean((1, 2)))
        return torch.stack(errors).mean(0).cpu().numpy() if errors else np.zeros(state_history.shape[0])

    def _against_previous(self, plan: dict[str, torch.Tensor]) -> tuple[np.ndarray, np.ndarray]:
        s, prev = self._plans[-1]
        d = self.step - s
        n = self.config.horizon - d
        if n <= 0:
            zeros = np.zeros(plan["action"].shape[0])
            return zeros, zeros
        disagreement = (plan["action"][:, :n] - prev["action"][:, d:]).abs().mean((1, 2)).cpu().numpy()
        pred = {key: plan[key][:, :n] for key in ("action", "state") if key in plan}
        ref = {key: prev[key][:, d:] for key in pred}
        return disagreement, value_function(stage_cost_sequence(pred, ref, self.config))

    def _action_excess(self, actions: torch.Tensor) -> np.ndarray:
        if self.low is None:
            return np.zeros(actions.shape[0])
        first = actions[:, : self.config.n_action_steps]
        excess = (self.low - first).clamp(min=0) + (first - self.high).clamp(min=0)
        return excess.sum(-1).mean(-1).cpu().numpy()

    def _score(self, b: int) -> None:
        history = np.stack(self.signals, 1)  # (B, R, S)
        score = np.array([self.combination.score(features(h))[-1] for h in history])
        self.scores.append(score)
        if self.alarm_step is None:
            self.alarm_step = np.full(b, -1)
        new = (score > self.combination.threshold) & (self.alarm_step < 0)
        for env in np.flatnonzero(new):
            logging.warning(f"Viper failure monitor: alarm at step {self.step} (env {env}, score {score[env]:.2f} > "
                            f"{self.combination.threshold:.2f})")
        self.alarm_step = np.where(new, self.step, self.alarm_step)

    def episode_signals(self, env: int = 0) -> np.ndarray:
        """(R, S) signals of one environment over this episode's re-plans."""
        return np.stack([row[env] for row in self.signals]) if self.signals else np.zeros((0, len(SIGNALS)))


def action_range(stats: dict, key: str = "action") -> tuple[np.ndarray, np.ndarray]:
    """The demonstrations' action range in the policy's normalised units (mean/std normalisation),
    from LeRobot dataset statistics ({key: {"min", "max", "mean", "std"}})."""
    s = {k: np.asarray(v, dtype=float) for k, v in stats[key].items()}
    std = np.where(s["std"] > 0, s["std"], 1.0)
    return (s["min"] - s["mean"]) / std, (s["max"] - s["mean"]) / std


def attach(policy, preprocessor, combination: Path | Combination | None, **kwargs) -> FailureMonitor:
    """A `FailureMonitor` on `policy` (its `monitor`), with the demonstrations' action range from the
    preprocessor's normalisation statistics and the fitted combination (a path or a Combination)."""
    from lerobot.processor import NormalizerProcessorStep
    from lerobot.utils.constants import ACTION

    if isinstance(combination, str | Path):
        combination = Combination.load(combination)
    steps = [s for s in getattr(preprocessor, "steps", []) if isinstance(s, NormalizerProcessorStep)]
    stats = steps[0].stats.get(ACTION, {}) if steps else {}
    low, high = action_range({ACTION: stats}, ACTION) if {"min", "max", "mean", "std"} <= set(stats) else (None, None)
    policy.monitor = FailureMonitor(policy.config, low, high, combination, **kwargs)
    return policy.monitor
