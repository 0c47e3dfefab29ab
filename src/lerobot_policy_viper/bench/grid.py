"""The benchmark grid: what a cell is (task x policy x input track x training seed), the CPU-sized
policy configurations, the input tracks and their budgets, and the named grids.

Every policy trains with the real `lerobot-train` on the same recorded data and is evaluated with
the real `lerobot-eval` on the same held-out seeds; only the `--policy.*` flags differ. Learning
rates are constant after warm-up, so the checkpoint at a mark is what that much training gives.
"""

from dataclasses import dataclass, field
from pathlib import Path

from ..tasks.tasks import TASKS
from . import sizes

CONFIGS = Path(__file__).resolve().parents[3] / "configs"
EVAL_SEED = 100_000  # held-out seeds 100000+, the same for every policy
EVAL_EPISODES = 50
DEMOS = 50


@dataclass(frozen=True)
class Track:
    """An input track: what every policy sees, and the training budget of one cell."""

    name: str
    image_size: tuple[int, int] | None  # None: joints + object poses; else top camera + joints
    budget_min: float
    marks_min: tuple[float, ...]  # checkpoints evaluated, minutes of training wall-clock
    save_min: float  # checkpoint spacing (the mark's checkpoint is the nearest one)
    eval_min: float  # minutes per lerobot-eval of 50 episodes, for the plan where no cell has measured it

    @property
    def obs_type(self) -> str:
        return "state" if self.image_size is None else "pixels_agent_pos"


TRACKS = {
    "state": Track("state", None, budget_min=20, marks_min=(10, 20), save_min=2.5, eval_min=3),
    # Camera evaluations of 50 episodes took 14 min (DP) and 22 min (Viper) on 2026-12-16 (probe 0.36 s).
    "camera": Track("camera", (96, 128), budget_min=60, marks_min=(30, 60), save_min=2.5, eval_min=15),
}


@dataclass(frozen=True)
class PolicySpec:
    """A policy configuration of the benchmark.

    Args:
        name: the name in the tables ("viper", "act", "dp", or a Viper variant).
        flags: lerobot-train flags per track (besides data, output, steps and checkpoints).
        eval_modes: inference modes evaluated from one trained model: name -> lerobot-eval
            `--policy.*` overrides (ACT: its chunking, mu = 1, temporal ensembling).
        s_per_step: seconds per training step per track on this machine, for the checkpoint
            spacing in steps (the recorded wall-clock of each checkpoint is what the curves use).
        lr_flags: the learning-rate flags the lr search sets, formatted with the value.
        trains_as: share the trained models of another spec (an inference-only variant).
        step_headroom: `--steps` is the budget's calibrated step count times this, so that the
            wall-clock budget, not the calibration, ends training (a policy faster than its
            s_per_step still trains for the whole budget). 1.0 for schedules that decay over
            `--steps` (cosine): they then anneal to zero at the budget's calibrated step count.
        compare_to: the policy the report's verdicts measure this one against (a baseline against
            Viper, a Viper variant against Viper, an ACT variant against ACT, mode by mode).
    """

    name: str
    flags: dict[str, tuple[str, ...]]
    eval_modes: dict[str, tuple[str, ...]] = field(default_factory=lambda: {"default": ()})
    s_per_step: dict[str, float] = field(default_factory=dict)
    lr_flags: tuple[str, ...] = ("--policy.optimizer_lr={lr}",)
    trains_as: str | None = None
    step_headroom: float = 1.5
    compare_to: str = "viper"


COMMON = ("--policy.device=cpu", "--policy.push_to_hub=false", "--trackio.enable=false", "--num_workers=2",
          "--log_freq=50")
# viper-bench's Viper executes the paper's mode (mu = 1, no ensembling) whatever a preset's default is, so that
# its cells stay comparable across preset changes; the other execution modes are the REPLANNING variants.
PAPER_MODE = ("--policy.n_action_steps=1", "--policy.temporal_ensemble_coeff=null")
# Every Viper cell trains at a constant learning rate after warm-up, the grid's rule (module docstring): the
# camera preset's cosine anneals over `--steps`, which viper-bench sets to 1.5x the budget's calibrated count, so
# it would be cut off mid-anneal at a mark; the preset's own schedule is measured by benchmarks/camera_curve.py.
CONSTANT_LR = ("--policy.scheduler=constant_with_warmup",)
_VIPER = {"state": (f"--config_path={CONFIGS / 'viper_cpu_state.json'}", *CONSTANT_LR, *PAPER_MODE),
          "camera": (f"--config_path={CONFIGS / 'viper_cpu_pixels.json'}", *CONSTANT_LR, *PAPER_MODE)}
# ACT and DP at the CPU sizes of `bench.sizes` (Viper's are in its presets, checked against them).
_ACT = ("--policy.type=act", *sizes.flags(sizes.ACT), "--policy.optimizer_lr=1e-4",
        "--policy.optimizer_lr_backbone=1e-4", "--seed=1000")
_DP = ("--policy.type=diffusion", *sizes.flags(sizes.DP), "--policy.scheduler_name=constant_with_warmup", "--seed=1000")
_DP_CAMERA = sizes.flags(sizes.DP_CAMERA)

POLICIES: dict[str, PolicySpec] = {
    "viper": PolicySpec("viper", _VIPER, s_per_step={"state": 0.9, "camera": 3.3}),
    "act": PolicySpec(
        "act", {"state": (*_ACT, "--batch_size=32"), "camera": (*_ACT, "--batch_size=32")},
        eval_modes={"chunk": (), "mu1": ("--policy.n_action_steps=1",),
                    "ensemble": ("--policy.n_action_steps=1", "--policy.temporal_ensemble_coeff=0.01")},
        s_per_step={"state": 0.5, "camera": 1.4},
        lr_flags=("--policy.optimizer_lr={lr}", "--policy.optimizer_lr_backbone={lr}")),
    "dp": PolicySpec("dp", {"state": (*_DP, "--batch_size=32"),
                            "camera": (*_DP, *_DP_CAMERA, "--batch_size=32")},
                     s_per_step={"state": 0.3, "camera": 1.5}),
    # Viper's Table II ablations and the attribution study (each switch alone).
    "viper-actions-only": PolicySpec("viper-actions-only", {k: (*v, "--policy.predict_states=false") for k, v in _VIPER.items()},
                                     s_per_step={"state": 0.9}),
    "viper-horizon1": PolicySpec("viper-horizon1", {k: (*v, "--policy.horizon=1", "--policy.image_target_steps=[1]",
                                                        "--policy.image_history_frames=1")
                                                    for k, v in _VIPER.items()}, s_per_step={"state": 0.5}),
    "viper-no-soft-constraints": PolicySpec(
        "viper-no-soft-constraints", {k: (*v, "--policy.use_static_encoding=false", "--policy.use_dynamic_encoding=false")
                                      for k, v in _VIPER.items()}, s_per_step={"state": 0.9}),
    "viper-one-extero-frame": PolicySpec(
        "viper-one-extero-frame", {k: (*v, "--policy.image_history_frames=1", "--policy.image_target_steps=[50]")
                                   for k, v in _VIPER.items()}, s_per_step={"state": 0.8}),
    "viper-proprio-1": PolicySpec("viper-proprio-1", {k: (*v, "--policy.proprio_input_steps=1")
                                                      for k, v in _VIPER.items()}, s_per_step={"state": 0.9}),
    # The cosine schedule anneals over `--steps`, so its s_per_step should be the day's rate. 1.0 s is what
    # the cosine run itself took over its first 250 steps on 2026-12-15 (earlier days: 0.9-1.4 s); with the
    # 1.2 s of the previous session it would have annealed to zero at 17 of its 20 minutes.
    "viper-cosine": PolicySpec("viper-cosine", {k: (*v, "--policy.scheduler=cosine_annealing_with_warmup")
                                                for k, v in _VIPER.items()}, s_per_step={"state": 1.0},
                               step_headroom=1.0),
    # ACT's side of the attribution: its conditional-VAE objective (kl_weight 10) switched off. Without
    # the VAE encoder (4 layers over the 50 actions) a state-track step took 0.21 s on 2026-12-15, not ACT's 0.5.
    "act-no-vae": PolicySpec(
        "act-no-vae", {"state": (*_ACT, "--policy.use_vae=false", "--batch_size=32")},
        eval_modes={"chunk": (), "ensemble": ("--policy.n_action_steps=1", "--policy.temporal_ensemble_coeff=0.01")},
        s_per_step={"state": 0.21}, lr_flags=("--policy.optimizer_lr={lr}", "--policy.optimizer_lr_backbone={lr}"),
        compare_to="act"),
    "viper-chunked": PolicySpec("viper-chunked", _VIPER, eval_modes={"mu50": ("--policy.n_action_steps=50",)},
                                s_per_step={"state": 0.9}, trains_as="viper"),
    "viper-mu5": PolicySpec("viper-mu5", _VIPER, eval_modes={"mu5": ("--policy.n_action_steps=5",)},
                            s_per_step={"state": 0.9}, trains_as="viper"),
    # Re-planning every step with ACT's temporal ensembling over the last horizon's plans (a remedy tried for
    # mu = 1's late departures and slow pace on Stack Cube and Cube Storage; the paper's mode has none).
    "viper-ensemble": PolicySpec("viper-ensemble", _VIPER,
                                 eval_modes={"ensemble": ("--policy.n_action_steps=1",
                                                          "--policy.temporal_ensemble_coeff=0.01")},
                                 s_per_step={"state": 0.9}, trains_as="viper"),
    # The token-count option of the step-cost study (docs/performance.md) ablated for success: each camera's layer4 map average-pooled 2x2
    # (3x4 -> 2x2 image tokens per frame at 96x128; 15x20 -> 8x10 at 480x640). 12% off a camera
    # step in `benchmarks/profile_policy.py`, so calibrated 10% below Viper's 3.3 s.
    "viper-pool2": PolicySpec("viper-pool2", {"camera": (*_VIPER["camera"], "--policy.image_token_pool=2")},
                              s_per_step={"camera": 3.0}),
}


@dataclass(frozen=True)
class Cell:
    """One trained model: task x policy x input track x training seed (x learning rate)."""

    task: str
    policy: str
    track: str
    seed: int = 0
    lr: float | None = None  # set by the learning-rate search; None: the policy's own
    budget_min: float | None = None  # None: the track's
    marks_min: tuple[float, ...] | None = None  # None: the track's marks within the budget

    @property
    def key(self) -> str:
        lr = "" if self.lr is None else f"/lr{self.lr:g}"
        budget = "" if self.budget_min is None else f"/{self.budget_min:g}min"
        return f"{self.task}/{self.track}/{self.policy}/seed{self.seed}{lr}{budget}"

    @property
    def train_key(self) -> str:
        """The folder of the trained model (shared by inference-only variants)."""
        trains_as = self.spec.trains_as or self.policy
        return self.key.replace(f"/{self.policy}/", f"/{trains_as}/")

    @property
    def budget(self) -> float:
        return self.budget_min or self.track_spec.budget_min

    @property
    def marks(self) -> tuple[float, ...]:
        if self.marks_min is not None:
            return self.marks_min
        return tuple(m for m in self.track_spec.marks_min if m <= self.budget) or (self.budget,)

    @property
    def spec(self) -> PolicySpec:
        return POLICIES[self.policy]

    @property
    def track_spec(self) -> Track:
        return TRACKS[self.track]

    def train_flags(self, lr: float | None = None) -> list[str]:
        """lerobot-train flags; `lr` (the lr search's choice) applies where the cell sets none."""
        flags = [*self.spec.flags[self.track], *COMMON, f"--seed={1000 + self.seed}"]
        if self.lr is not None or lr is not None:
            flags += [f.format(lr=self.lr if self.lr is not None else lr) for f in self.spec.lr_flags]
        return flags

    @property
    def eval_modes(self) -> dict[str, tuple[str, ...]]:
        """The inference modes evaluated: all of the policy's, or its first in the lr search."""
        modes = self.spec.eval_modes
        return dict([next(iter(modes.items()))]) if self.lr is not None else modes

    def estimated_min(self, eval_min: dict[tuple[str, str, str], float] | None = None) -> float:
        """Training budget (0 for an inference-only variant) plus its evaluations, each as long as
        `eval_min[(policy, track, mode)]` (what the finished cells measured, `measured_eval_min`)
        or, where no cell has measured one, the track's estimate."""
        measured = eval_min or {}
        per_mark = sum(measured.get((self.policy, self.track, mode), self.track_spec.eval_min) for mode in self.eval_modes)
        return (0.0 if self.spec.trains_as else self.budget) + len(self.marks) * per_mark


BASELINES = ("viper", "act", "dp")
ABLATIONS = ("viper-actions-only", "viper-horizon1", "viper-no-soft-constraints")
# Each of Viper's ingredients switched alone: state prediction, the exteroceptive history (one frame),
# the proprio history (the current state only), mu = 1 re-planning (chunked: mu = 50), the lr schedule;
# and from ACT's side, its conditional-VAE objective switched off (ACT's lr, 1e-4, from the search).
ATTRIBUTION = ("viper-actions-only", "viper-one-extero-frame", "viper-proprio-1", "viper-chunked", "viper-cosine",
               "act-no-vae")
# The re-planning interval: Viper's trained model executed mu = 5 (the paper's Fig. 6) and mu = 50 (a whole
# chunk, as ACT by default) actions per plan instead of mu = 1, and mu = 1 with temporal ensembling, on every task.
REPLANNING = ("viper-mu5", "viper-chunked", "viper-ensemble")
# Camera-track variants of Viper against Viper on the same camera data, budget and seeds.
CAMERA_ABLATIONS = ("viper-pool2",)
# The tasks of the camera track and of the ablations.
TWO_TASKS = ("TransferCube-v0", "Insertion-v0")
# The longer budget (issue 33): the tasks where 20 minutes left Viper short of Table I, Viper in its three
# execution modes (one trained model) and ACT, each checkpoint evaluated at 20, 60 and 120 minutes.
LONGER_TASKS = ("StackCube-v0", "CubeStorage-v0", "Insertion-v0")
LONGER_POLICIES = ("viper", "viper-mu5", "viper-chunked", "viper-ensemble", "act")
LONGER_MIN = 120
LONGER_MARKS = (20, 60, 120)
LR_VALUES = (3e-5, 1e-4, 3e-4)
LR_SEARCH_MIN = 10  # short runs


def grid(name: str, seeds: int = 1) -> list[Cell]:
    """The named grid: "lr-search", "state", "camera", "ablations", "attribution", "replanning",
    "camera-ablations", "longer", or "all"."""
    tasks = list(TASKS)
    grids = {
        "lr-search": [Cell("TransferCube-v0", p, "state", 0, lr, LR_SEARCH_MIN) for p in BASELINES for lr in LR_VALUES],
        "state": [Cell(t, p, "state", s) for t in tasks for p in BASELINES for s in range(seeds)],
        "camera": [Cell(t, p, "camera", s) for t in TWO_TASKS for p in BASELINES for s in range(seeds)],
        "ablations": [Cell(t, p, "state", s) for t in TWO_TASKS for p in ABLATIONS for s in range(seeds)],
        "attribution": [Cell("TransferCube-v0", p, "state", s) for p in ATTRIBUTION for s in range(seeds)],
        "replanning": [Cell(t, p, "state", s) for t in tasks for p in REPLANNING for s in range(seeds)],
        "camera-ablations": [Cell(t, p, "camera", s) for t in TWO_TASKS for p in CAMERA_ABLATIONS
                             for s in range(seeds)],
        # A second training seed on Stack Cube, whatever `seeds` says for the other tasks.
        "longer": [Cell(t, p, "state", s, budget_min=LONGER_MIN, marks_min=LONGER_MARKS) for t in LONGER_TASKS
                   for s in range(max(seeds, 2 if t == "StackCube-v0" else 1)) for p in LONGER_POLICIES],
    }
    if name == "all":
        cells = [c for g in ("lr-search", "state", "ablations", "attribution", "replanning", "camera",
                             "camera-ablations", "longer") for c in grids[g]]
        return list(dict.fromkeys(cells))  # a cell shared by two studies runs once
    if name not in grids:
        raise ValueError(f"Unknown grid {name!r}; valid: {sorted(grids) + ['all']}.")
    return grids[name]
