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
- `elapsed`: the control step / `episode_steps` (what "still running at step T" measures);
- `progress_lag`: how far the episode has fallen behind the demonstrations, / `episode_steps`:
  the control step minus the demonstration step its proprio state has reached (`Progress`: each
  demonstration followed forward from its start, the lag of the demonstrations it follows most
  closely). A stall raises it by one step per step; a policy that is slower than the expert all
  along raises it from the start. 0 without a reference.

The combination is a logistic regression over the running means and maxima of the signals it
names (causal: each uses only re-plans up to now), fitted on episodes of training seeds (`fit_combination`);
its threshold is set so that a given fraction of the training seeds' successful episodes raise
an alarm: one constant, or (`threshold_by_step`, an option the failure report scores beside it) a
curve over the control step set from how high the successful episodes score by then. The monitor
raises `alarm` from the first re-plan whose score exceeds it, and logs one line per environment
when it does.
"""

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..configuration_viper import ViperConfig
from .lyapunov import stage_cost_sequence, value_function

SIGNALS = ("state_error", "plan_disagreement", "v_n", "action_excess", "elapsed", "progress_lag")
# The signals of the episodes and combinations recorded before `progress_lag` existed.
SIGNALS_V1 = SIGNALS[:5]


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
    # The demonstrations' normalised proprio states that `progress_lag` follows (each (T_i / stride, S)),
    # so that a saved combination carries what its monitor needs; None when it does not use the signal.
    reference: list | None = None
    reference_stride: int = 1
    # The threshold by control step (None: `threshold` everywhere): entry k holds for steps
    # [k * threshold_stride, (k + 1) * threshold_stride), the last one beyond.
    threshold_curve: list[float] | None = None
    threshold_stride: int = 25

    def threshold_at(self, step) -> np.ndarray | float:
        """The alarm threshold at control step(s) `step`."""
        if self.threshold_curve is None:
            return self.threshold if np.isscalar(step) else np.full(np.shape(step), self.threshold)
        k = np.minimum(np.asarray(step) // self.threshold_stride, len(self.threshold_curve) - 1)
        return np.asarray(self.threshold_curve)[k]

    def score(self, feats: np.ndarray) -> np.ndarray:
        """Scores of `features` of this combination's signals (columns in `self.signals` order)."""
        z = (np.asarray(feats) - np.asarray(self.center)) / np.asarray(self.scale)
        return 1.0 / (1.0 + np.exp(-z @ np.asarray(self.weights)))

    def columns(self, names: tuple[str, ...] = SIGNALS) -> list[int]:
        """Where this combination's signals sit in a row of `names`."""
        return [names.index(s) for s in self.signals]

    def save(self, path: Path) -> None:
        Path(path).write_text(json.dumps(asdict(self)))

    @classmethod
    def load(cls, path: Path) -> "Combination":
        data = json.loads(Path(path).read_text())
        data["signals"] = tuple(data["signals"])
        unknown = [s for s in data["signals"] if s not in SIGNALS]
        if unknown:
            raise ValueError(f"{path}: fitted on signals {unknown} that this monitor does not compute ({SIGNALS}).")
        if "progress_lag" in data["signals"] and not data.get("reference"):
            raise ValueError(f"{path}: uses progress_lag but holds no demonstration reference.")
        return cls(**data)


def fit_combination(episodes: list[dict], false_alarm_target: float = 0.1, l2: float = 1e-2,
                    steps: int = 500, signals: tuple[str, ...] = SIGNALS, by_step: bool = False) -> Combination:
    """Fit the combination on training episodes: each a dict with "signals" (R, len(signals)),
    "failed" and, for `by_step`, "plan_steps" (R,).

    Every re-plan of an episode is one example labelled with the episode's outcome, weighted so
    that each episode counts once; the threshold is the (1 - false_alarm_target) quantile of the
    successful episodes' highest score, so that about that fraction of them raise an alarm; with
    `by_step`, also a threshold curve (`threshold_by_step`)."""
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
    combo = Combination(theta.detach().tolist(), center.tolist(), scale.tolist(), 0.0, false_alarm_target, tuple(signals),
                        fitted_on={"episodes": len(episodes), "failed": int(sum(e["failed"] for e in episodes))})
    peaks = [combo.score(f).max() for f, e in zip(feats, episodes, strict=True) if not e["failed"]]
    combo.threshold = float(np.quantile(peaks, 1.0 - false_alarm_target))
    if by_step:
        successes = [(np.asarray(e["plan_steps"]), combo.score(f)) for f, e in zip(feats, episodes, strict=True)
                     if not e["failed"]]
        combo.threshold_curve = threshold_by_step(successes, false_alarm_target, combo.threshold_stride)
    return combo


def threshold_by_step(successes: list[tuple[np.ndarray, np.ndarray]], false_alarm_target: float,
                      stride: int = 25) -> list[float]:
    """A threshold curve over the control step from successful episodes' (plan steps, scores):
    entry k is a quantile, over the successes, of each one's highest score up to the end of bin k
    (an episode that ended before holds its last); the quantile is the lowest on a grid from
    1 - `false_alarm_target` up to 1 at which at most that fraction of the successes ever exceed
    the curve (at 1 none does: the curve is their running maximum's envelope)."""
    end = max(int(steps[-1]) for steps, _ in successes) + 1
    bins = np.arange(stride - 1, end + stride - 1, stride)  # the last step of each bin
    running = np.stack([np.maximum.accumulate(scores)[np.clip(np.searchsorted(steps, bins, "right") - 1, 0, None)]
                        for steps, scores in successes])  # (episodes, bins): highest score up to each bin's end

    def false_alarms(curve):
        return np.mean([(scores > curve[np.minimum(steps // stride, len(curve) - 1)]).any()
                        for steps, scores in successes])

    for level in np.linspace(1.0 - false_alarm_target, 1.0, 21):
        curve = np.quantile(running, level, axis=0)
        if false_alarms(curve) <= false_alarm_target:
            return curve.tolist()
    return running.max(0).tolist()


class Progress:
    """How far each environment's episode has got along the demonstrations, followed online.

    Every demonstration i keeps a phase p_i per environment, the demonstration step its proprio
    state has reached: at each update it moves forward (never back) to the nearest of the
    demonstration's states p_i .. p_i + 2 d + 2 (d the control steps since the last update, so an
    episode may run up to twice the expert's speed). The lag is the control step minus the phase,
    averaged over the `k` demonstrations the episode has followed most closely so far (smallest
    mean distance at their phases).

    Args:
        reference: the demonstrations' normalised proprio states, each (T_i, S), every `stride`-th step.
        stride: the demonstration steps between two rows of `reference`.
        k: how many of the closest demonstrations the lag averages.
    """

    def __init__(self, reference: list, stride: int = 1, k: int = 5):
        if not len(reference):
            raise ValueError("Progress needs at least one demonstration.")
        lengths = [len(r) for r in reference]
        if min(lengths) < 1 or stride < 1 or k < 1:
            raise ValueError(f"bad reference: lengths {min(lengths)}.., stride {stride}, k {k}.")
        tmax = max(lengths)
        # the last state held past a demonstration's end, as the dataset pads
        self.ref = torch.stack([torch.as_tensor(np.asarray(r, dtype=np.float32))[
            torch.clamp(torch.arange(tmax), max=n - 1)] for r, n in zip(reference, lengths, strict=True)])  # (D, T, S)
        self.last = torch.tensor(lengths) - 1  # (D,)
        self.stride, self.k = stride, min(k, len(reference))
        self.reset()

    def reset(self) -> None:
        self.phase = None  # (B, D) rows of `ref`
        self.distance = None  # (B, D) summed distance at the phases
        self.step = 0

    def rows(self) -> list:
        """The reference as given (each demonstration's own rows, as lists): what a combination saves."""
        return [self.ref[i, :n + 1].tolist() for i, n in enumerate(self.last.tolist())]

    def update(self, state: torch.Tensor, step: int) -> np.ndarray:
        """The current (B, S) normalised proprio state at control step `step` -> (B,) lag in steps."""
        state = state.detach().float().cpu()
        b, d = state.shape[0], self.ref.shape[0]
        if self.phase is None:
            self.phase, self.distance = torch.zeros(b, d, dtype=torch.long), torch.zeros(b, d)
            window = 1
        else:
            window = (2 * (step - self.step) + 2) // self.stride + 1
        idx = torch.minimum(self.phase[..., None] + torch.arange(window), self.last[None, :, None])  # (B, D, W)
        rows = self.ref[torch.arange(d)[None, :, None], idx]  # (B, D, W, S)
        dist = (rows - state[:, None, None]).norm(dim=-1)  # (B, D, W)
        best = dist.argmin(-1, keepdim=True)
        self.phase = idx.gather(-1, best)[..., 0]
        self.distance += dist.gather(-1, best)[..., 0]
        self.step = step
        closest = self.distance.topk(self.k, dim=1, largest=False).indices  # (B, k)
        lag = step - self.stride * self.phase.gather(1, closest).float()
        return lag.mean(1).numpy()


REFERENCE_STRIDE, REFERENCE_DEMOS = 2, 20  # what `progress_lag` follows: every 2nd step of 20 demonstrations


def reference_states(states: list, stats: dict, stride: int = REFERENCE_STRIDE,
                     limit: int = REFERENCE_DEMOS) -> list:
    """Raw proprio states of demonstrations (each (T_i, S)) -> the `Progress` reference: every
    `stride`-th step of the first `limit`, in the policy's mean/std units (`stats`: its
    `OBS_STATE` statistics), as lists (what a saved combination holds)."""
    mean, std = (np.asarray(stats[k], dtype=float) for k in ("mean", "std"))
    std = np.where(std > 0, std, 1.0)
    return [np.round((np.asarray(s, dtype=float)[::stride] - mean) / std, 4).tolist() for s in states[:limit]]


class FailureMonitor:
    """The signals at every re-plan, and with a `Combination`, its score and alarm.

    Args:
        config: the policy's config (horizon, mu, the cost weights of V_N).
        action_low, action_high: the demonstrations' action range in normalised units (A,), from
            the dataset statistics (`action_range`); None leaves `action_excess` at 0.
        combination: the fitted combination (None: signals only, no alarm).
        k: how many past plans the state forecast error reads.
        episode_steps: the step limit `elapsed` and `progress_lag` divide by.
        progress: what `progress_lag` follows (default: the combination's reference, if it has one;
            None leaves the signal at 0).
    """

    def __init__(self, config: ViperConfig, action_low=None, action_high=None, combination: Combination | None = None,
                 k: int = 5, episode_steps: int = 400, progress: Progress | None = None):
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}.")
        self.config, self.combination, self.k, self.episode_steps = config, combination, k, episode_steps
        self.low = None if action_low is None else torch.as_tensor(action_low, dtype=torch.float32)
        self.high = None if action_high is None else torch.as_tensor(action_high, dtype=torch.float32)
        if progress is None and combination is not None and combination.reference:
            progress = Progress(combination.reference, combination.reference_stride)
        self.progress = progress
        self.columns = combination.columns() if combination is not None else None
        self.reset()

    def reset(self) -> None:
        self.step = -1
        self.signals: list[np.ndarray] = []  # (B, S) per re-plan
        self.plan_steps: list[int] = []  # the control step of each re-plan
        self.scores: list[np.ndarray] = []
        self._plans: list[tuple[int, dict[str, torch.Tensor]]] = []
        self.alarm_step: np.ndarray | None = None
        if self.progress is not None:
            self.progress.reset()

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
        if self.progress is not None and state_history is not None:
            row[:, SIGNALS.index("progress_lag")] = self.progress.update(state_history[:, -1], step) / self.episode_steps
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
        history = np.stack(self.signals, 1)[..., self.columns]  # (B, R, the combination's signals)
        score = np.array([self.combination.score(features(h))[-1] for h in history])
        self.scores.append(score)
        if self.alarm_step is None:
            self.alarm_step = np.full(b, -1)
        threshold = self.combination.threshold_at(self.step)
        new = (score > threshold) & (self.alarm_step < 0)
        for env in np.flatnonzero(new):
            logging.warning(f"Viper failure monitor: alarm at step {self.step} (env {env}, score {score[env]:.2f} > "
                            f"{threshold:.2f})")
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


def attach(policy, preprocessor, combination: Path | Combination | None, demonstrations: list | None = None,
           **kwargs) -> FailureMonitor:
    """A `FailureMonitor` on `policy` (its `monitor`), with the demonstrations' action range from the
    preprocessor's normalisation statistics and the fitted combination (a path or a Combination).
    `demonstrations` (raw proprio states, each (T_i, S); e.g. `reference.Demonstrations.states`)
    give `progress_lag` its reference when the combination does not carry one."""
    from lerobot.configs.types import NormalizationMode
    from lerobot.processor import NormalizerProcessorStep
    from lerobot.utils.constants import ACTION, OBS_STATE

    if isinstance(combination, str | Path):
        combination = Combination.load(combination)
    steps = [s for s in getattr(preprocessor, "steps", []) if isinstance(s, NormalizerProcessorStep)]
    stats = steps[0].stats if steps else {}
    act = stats.get(ACTION, {})
    low, high = action_range({ACTION: act}, ACTION) if {"min", "max", "mean", "std"} <= set(act) else (None, None)
    if demonstrations is not None and "progress" not in kwargs:
        if policy.config.normalization_mapping.get("STATE") != NormalizationMode.MEAN_STD or OBS_STATE not in stats:
            raise ValueError("progress_lag needs the policy's observation.state normalised by mean/std statistics.")
        kwargs["progress"] = Progress(reference_states(demonstrations, stats[OBS_STATE]), REFERENCE_STRIDE)
    policy.monitor = FailureMonitor(policy.config, low, high, combination, **kwargs)
    return policy.monitor
