"""Closed-loop stability analysis of a trained Viper checkpoint on a `viper_aloha` task.

The checkpoint runs in the environment; at a given step a perturbation is applied (push an
object, offset the arm joints, hold a gripper open); at every re-planning step the model's
predicted sequence is scored against a reference trajectory built from the demonstrations
(`reference.py`) with the training loss's d_X and d_U, giving l(n), V_N(n), its first
difference, eq. 10 and alpha(n) (`lyapunov.py`).

For camera policies the image term of d_X is left out of the analysis: a blend of demonstration
images is no reference for the current scene (the paper makes the same point, §III-B (3)), so
l and V_N use the proprio and action terms; for environment-state policies the object-pose
term is included.
"""

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors
from lerobot.processor import NormalizerProcessorStep
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from ..modeling_viper import ViperPolicy
from ..tasks.closed_loop import make_env, run_episode
from ..tasks.constants import EPISODE_STEPS
from ..tasks.env import AlohaTaskEnv
from ..tasks.recording import Recording
from ..tasks.simulator import ARM_QPOS
from ..tasks.tasks import get_task
from .lyapunov import (
    PAIRINGS,
    alpha_estimates,
    decrease_holds,
    first_stages,
    perturbation_summary,
    segments,
    stage_cost_sequence,
)
from .reference import Demonstrations, build_reference

KINDS = ("push", "joints", "gripper", "drift")
SUDDEN_KINDS = KINDS[:3]  # one event at `step`; "drift" grows from it to the episode's end
GRIPPER_ACTION = {"left": 6, "right": 13}
ARM_ACTION = {"left": slice(0, 6), "right": slice(7, 13)}  # arm joint targets in the 14-dim action


@dataclass
class Perturbation:
    """`push`: move object `target` (index) by `offset` (x, y, z metres);
    `joints`: add `offset` (6 radians, or one value for all) to arm `target` ("left"/"right");
    `gripper`: hold gripper `target` open for `duration` steps;
    `drift`: from `step` on, add `offset` (6 radians per step, or one value for all) times the steps
    since `step` to the joint targets of arm `target` (an actuator calibration that drifts: the arm
    settles ever further from where the policy commands it, so failure comes some time after the
    onset, not at it)."""

    kind: str
    step: int
    target: str | int = 0
    offset: tuple[float, ...] = (0.03, 0.0, 0.0)
    duration: int = 20

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"Unknown perturbation kind {self.kind!r}; valid: {KINDS}.")
        if self.step < 1:
            raise ValueError(f"Perturbation step must be >= 1, got {self.step}.")
        if self.kind in ("joints", "gripper", "drift") and self.target not in ARM_QPOS:
            raise ValueError(f"{self.kind} perturbation needs target 'left' or 'right', got {self.target!r}.")

    @classmethod
    def parse(cls, text: str) -> "Perturbation":
        """'push:150:0:0.03,0,0' | 'joints:200:right:0.2' | 'gripper:250:right:30' | 'drift:60:right:0.001'."""
        parts = text.split(":")
        if len(parts) != 4:
            raise ValueError(f"Perturbation must be kind:step:target:value, got {text!r}.")
        kind, step, target, value = parts
        target = int(target) if target.isdigit() else target
        if kind == "gripper":
            return cls(kind, int(step), target, duration=int(value))
        return cls(kind, int(step), target, offset=tuple(float(v) for v in value.split(",")))

    def apply(self, env: AlohaTaskEnv) -> bool:
        """Change the simulation (push, joints); True if it did. `gripper` and `drift` act through `override`."""
        if self.kind == "push":
            env.sim.move_object(int(self.target), self.offset)
        elif self.kind == "joints":
            env.sim.offset_arm(self.target, self.offset)
        return self.kind in ("push", "joints")

    def override(self, t: int, action: np.ndarray) -> np.ndarray:
        if self.kind == "gripper" and self.step <= t < self.step + self.duration:
            action = action.copy()
            action[GRIPPER_ACTION[self.target]] = 1.0
        elif self.kind == "drift" and t >= self.step:
            action = action.copy()
            action[ARM_ACTION[self.target]] += (t - self.step) * np.resize(np.asarray(self.offset, dtype=float), 6)
        return action


@dataclass
class StabilityReport:
    checkpoint: str
    task: str
    seed: int
    alpha: float
    perturbations: list[dict]
    steps: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def load_viper(checkpoint: str | Path) -> tuple[ViperPolicy, object, object]:
    cfg = PreTrainedConfig.from_pretrained(checkpoint)
    if cfg.type != "viper":
        raise ValueError(f"{checkpoint} is a {cfg.type!r} checkpoint; the stability analysis needs a Viper one.")
    policy = ViperPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    return policy, pre, post


def dataset_env(task: str, policy: ViperPolicy, dataset) -> AlohaTaskEnv:
    """The closed-loop env of `task` for `policy`, rendering as the recording at `dataset` did."""
    return make_env(task, policy.config.input_features, Recording.read(dataset))


def _normaliser(pre) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    step = next(s for s in pre.steps if isinstance(s, NormalizerProcessorStep))
    stats = step.stats
    return {k: (torch.as_tensor(stats[k]["mean"]).float(), torch.as_tensor(stats[k]["std"]).float())
            for k in (OBS_STATE, ACTION, OBS_ENV_STATE) if k in stats}


def _norm(x: np.ndarray, key: str, stats) -> torch.Tensor:
    mean, std = stats[key]
    return ((torch.as_tensor(x).float() - mean) / (std + 1e-8)).unsqueeze(0)


SEARCH = 10  # steps the reference clock may run ahead of the previous alignment per re-plan
ALIGNMENTS = ("none", "phase")


def align(ref_states: torch.Tensor, state: torch.Tensor, tau: int, lag: int) -> int:
    """`--align phase`: the reference time for the current state is the nearest reference state
    (normalised proprio, L1) among tau..tau+SEARCH+lag, never going back. A closed loop that runs
    slower or faster than the demonstrations, or is set back by a perturbation, is then compared
    with the matching phase of the reference, not with the clock. Note what this does: it fits
    the reference to the rollout, so V_N comes out lower than against the clock (`--align none`,
    the default, where the reference time is the episode step)."""
    end = min(len(ref_states), tau + SEARCH + max(lag, 0) + 1)
    d = (ref_states[tau:end] - state).abs().mean(-1)
    return tau + int(torch.argmin(d))


def paired(plan: dict[str, torch.Tensor], measured_state: torch.Tensor, pairing: str) -> dict[str, torch.Tensor]:
    """The predicted sequence in the stage cost's pairing (`lyapunov.PAIRINGS`): "nmpc" puts the
    measured x(n) at k = 0 and the predictions x_hat(n+1..n+N-1) at k = 1..N-1; "shifted" keeps
    the predictions x_hat(n+1..n+N) against u(0..N-1) as the training loss does."""
    if pairing == "shifted" or "state" not in plan:
        return dict(plan)
    states = torch.cat([measured_state[:, None], plan["state"][:, :-1]], dim=1)
    return {**plan, "state": states}


def _rollout(policy, pre, post, env: AlohaTaskEnv, seed: int, perturbations: list[Perturbation], reference,
             stats, max_steps: int, alignment: str = "none", pairing: str = "nmpc", noise_from: int | None = None
             ) -> tuple[list[int], np.ndarray, bool]:
    """One closed-loop episode; returns (re-plan steps, stage costs (re-plans, N), success).

    `noise_from`: from that step on, the executed actions are uniform noise over the action space
    (a control that should fail: the plans are still scored, the robot no longer follows them)."""
    noise = np.random.default_rng(seed)
    cfg, n = policy.config, policy.config.horizon
    costs, plan_steps = [], []
    ref_states = _norm(reference.states, OBS_STATE, stats)[0]
    seen, tau = None, 0

    def perturb(t, env):
        return any([p.apply(env) for p in perturbations if p.step == t])

    def score_replan(t, batch, action):
        nonlocal seen, tau
        if policy.last_plan is seen:  # this step executed a queued action
            return
        seen = policy.last_plan
        tau = align(ref_states, batch[OBS_STATE][0], tau, t - tau) if alignment == "phase" else t
        plan = paired({k: v for k, v in seen.items() if k in ("action", "state", "extero")}, batch[OBS_STATE], pairing)
        first_state = tau if pairing == "nmpc" else tau + 1  # x_ref(n+k) at k = 0, or x_ref(n+k+1)
        ref = {ACTION: _norm(reference.window("actions", tau, n), ACTION, stats),
               "state": _norm(reference.window("states", first_state, n), OBS_STATE, stats)}
        if not cfg.uses_images and "extero" in plan:
            steps = np.clip([tau + k for k in cfg.image_target_steps], 0, len(reference.env_states) - 1)
            ref["extero"] = _norm(reference.env_states[steps], OBS_ENV_STATE, stats)
        else:
            plan.pop("extero", None)
        costs.append(stage_cost_sequence(plan, ref, cfg)[0])
        plan_steps.append(t)

    def override(t, action):
        for p in perturbations:
            action = p.override(t, action)
        if noise_from is not None and t >= noise_from:
            action = noise.uniform(env.action_space.low, env.action_space.high)
        return action

    episode = run_episode(policy, pre, post, env, seed, max_steps, perturb=perturb, on_action=score_replan,
                          override=override)
    return plan_steps, np.stack(costs), episode.success


def analyse(checkpoint: str | Path, task: str, dataset: str | Path, perturbations: list[Perturbation],
            seed: int = 100_000, alpha: float = 0.5, max_steps: int = EPISODE_STEPS, neighbours: int = 5,
            window: int = 40, band: float = 0.5, alignment: str = "none", pairing: str = "nmpc",
            mu: int | None = None, noise_after_perturbation: bool = False,
            nominal_cache: dict | None = None) -> StabilityReport:
    """Run the checkpoint on `task` with `perturbations` and score every re-plan (see module doc).

    The same seed is also run without perturbations, for comparison (`V_N_nominal`). After each
    perturbation the bounded region is V_N <= (1 + band) * V_N before it (`lyapunov.perturbation_summary`).
    `alignment` ("none": reference time = episode step; "phase": `align`), `pairing`
    (`lyapunov.PAIRINGS`) and `mu` (actions executed per re-plan; default the checkpoint's) are
    recorded in the report. `noise_after_perturbation` replaces the executed actions by uniform
    noise from the first perturbation on (a control for which the analysis must report failure).
    `nominal_cache` (a dict shared across calls) keeps the unperturbed episode per checkpoint,
    task, seed and settings: a suite runs it once, not once per perturbation kind and control.
    """
    if alignment not in ALIGNMENTS:
        raise ValueError(f"Unknown alignment {alignment!r}; valid: {ALIGNMENTS}.")
    if pairing not in PAIRINGS:
        raise ValueError(f"Unknown pairing {pairing!r}; valid: {PAIRINGS}.")
    spec = get_task(task)
    for p in perturbations:
        if p.step >= max_steps:
            raise ValueError(f"Perturbation at step {p.step} is past the episode's end ({max_steps} steps).")
    policy, pre, post = load_viper(checkpoint)
    if mu is not None:
        if not 1 <= mu <= policy.config.horizon:
            raise ValueError(f"mu must be in 1..{policy.config.horizon} (the horizon), got {mu}.")
        policy.config.n_action_steps = mu
        policy.reset()
    mu = policy.config.n_action_steps
    env = dataset_env(task, policy, dataset)
    _, reset_info = env.reset(seed=seed)
    reference = build_reference(Demonstrations.load(dataset), reset_info["object_qpos"], k=neighbours)
    stats = _normaliser(pre)
    options = dict(alignment=alignment, pairing=pairing)
    key = (str(checkpoint), spec.name, seed, mu, max_steps, neighbours, alignment, pairing)
    if nominal_cache is not None and key in nominal_cache:
        nominal_steps, nominal_costs, nominal_success = nominal_cache[key]
    else:
        nominal_steps, nominal_costs, nominal_success = _rollout(policy, pre, post, env, seed, [], reference, stats,
                                                                 max_steps, **options)
        if nominal_cache is not None:
            nominal_cache[key] = nominal_steps, nominal_costs, nominal_success
    noise_from = min(p.step for p in perturbations) if noise_after_perturbation and perturbations else None
    plan_steps, costs, success = _rollout(policy, pre, post, env, seed, perturbations, reference, stats, max_steps,
                                          noise_from=noise_from, **options)
    env.close()

    v, l0, v_nom = costs.sum(1), first_stages(costs, mu), nominal_costs.sum(1)
    alphas = alpha_estimates(v, l0)
    holds = decrease_holds(v, l0, alpha)
    report = StabilityReport(str(checkpoint), spec.name, seed, alpha, [asdict(p) for p in perturbations])
    for i, t in enumerate(plan_steps):
        last = i + 1 >= len(v)
        report.steps.append({"step": t, "V_N": float(v[i]), "V_N_nominal": float(v_nom[i]) if i < len(v_nom) else None,
                             "l": float(l0[i]), "dV": None if last else float(v[i + 1] - v[i]),
                             "alpha": None if last or np.isnan(alphas[i]) else float(alphas[i]),
                             "eq10": None if last else bool(holds[i])})
    starts = [int(np.searchsorted(plan_steps, p.step)) for p in perturbations]
    ends = segments(starts, len(v))
    finite = alphas[np.isfinite(alphas)]
    report.summary = {
        "success": success,
        "nominal_success": nominal_success,
        "replans": len(plan_steps),
        "mu": mu,
        "alignment": alignment,
        "pairing": pairing,
        "noise_after_perturbation": noise_after_perturbation,
        "v_n": "N * J_N on the predicted sequence (lyapunov module doc)",
        "bounded_region_band": band,
        "fraction_eq10": float(holds.mean()) if holds.size else None,
        "alpha_min": float(finite.min()) if finite.size else None,
        "alpha_percentiles": {q: float(np.percentile(finite, q)) for q in (5, 25, 50, 75, 95)} if finite.size else {},
        "perturbations": [
            (asdict(perturbation_summary(v, at, end, band, window)) if at < len(v) else
             {"at": None, "reached": False, "note": f"the episode ended at step {plan_steps[-1]} (success) before it"})
            | {"kind": p.kind, "step": p.step}
            for p, at, end in zip(perturbations, starts, ends, strict=True)],
        "reference": {"neighbours": reference.neighbours, "weights": reference.weights},
    }
    return report
