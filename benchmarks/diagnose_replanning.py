"""Why re-planning every step (mu = 1) fails where executing 5 or 50 actions per plan succeeds:
each lead measured on one trained state-track checkpoint, on held-out seeds.

    .venv/bin/python benchmarks/diagnose_replanning.py --checkpoint <pretrained_model> --task StackCube-v0 \\
        [--seeds 20] [--first-seed 100000] [--mu 1 5 50] [--ensemble 0.01] [--max-steps 600] [--note "..."]

Per seed, the scripted demonstration of that seed (`demos.rollout.record_episode`: the expert's
actions at every step of the same initial poses) and, per mu, one closed-loop episode of the
checkpoint (`tasks.closed_loop.run_episode`, up to `--max-steps`, success at 400 steps counted
apart), and with `--ensemble m` one more at mu = 1 with ACT's temporal ensembling (weights
exp(-m i) over the last horizon's plans; key "1e"). Measured:

- **pauses the inputs cannot tell apart**: along the demonstration, the change of the model's
  normalised inputs (the proprio window and the environment-state frames) from one step to the
  next, and the longest run of steps with no change while the expert's next action stays the
  same and then changes (a pause longer than every history window: `pauses`);
- **departure inside each plan**: at every re-plan after the right arm has stopped, the first
  planned step k at which the right arm moves from its current command (`departure_k`); a policy
  that postpones leaves k near-constant while t advances (planned departure t + k keeps moving:
  slope of t + k over t near 1), a committed one counts k down (slope near 0);
- **consistency of consecutive plans**: mean |plan_t[k+1] - plan_{t+1}[k]| over k (normalised
  actions), per step, for plans one step apart (mu = 1);
- **open-loop against closed-loop error**: the action error against the expert's action at the
  same step, with the demonstration's own observations fed to the policy (open loop, teacher
  forcing) and along the policy's own episode (closed loop);
- **pace**: with the demonstration's observations fed in, how much of the expert's step each
  first action takes: the projection of (policy action - current joints) on (expert action -
  current joints) over the expert's squared step, per arm, at the steps where that arm moves
  (`step_share`; 1: the expert's pace, below 1: each executed action moves less than the expert's),
  over the whole demonstration and per reward stage the demonstration is at (`step_share_by_stage`);
- **closed-loop pace**: along the policy's own episode, per reward stage it is at and per arm, the
  mean step length |a - q| of its executed actions over the demonstration's mean step length at the
  same stage (`pace_by_stage`; 1: the expert's pace; no time alignment needed);
- **where the carried object is against its goal** (the task's first object against its second,
  `GOALS`: the cube above the container's opening, the red cube above the blue one, the peg in the
  socket's own frame, along its axis), per reward stage the episode is at: the closest lateral
  offset across the goal's axis, the offset along it and (Insertion) the angle between peg and
  socket there, the steps within the goal's lateral tolerance, and the stage's last offsets
  (`goal_approach_by_stage`; for the demonstration too);
- **lag**: per reward stage, the closed-loop episode's first step at that stage minus the
  demonstration's (`stage_lag`; None where the episode never reached it);
- **longer episodes**: success by 400 steps and by `--max-steps`;
- **normalisation statistics**: the dimensions whose standard deviation in the checkpoint's
  statistics is tiny (a small input noise becomes a large normalised one).

One JSON file (`--out`, default `benchmarks/results/replanning/<task>.json`) with the command,
commit, machine and note, the per-seed series and the summaries.
"""

import argparse
import datetime
import json
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import torch
from lerobot.envs.utils import preprocess_observation
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE

from lerobot_policy_viper.bench.machine import cpu_key, machine, machine_info
from lerobot_policy_viper.bench.runner import commit
from lerobot_policy_viper.demos.rollout import record_episode
from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.tasks import AlohaTaskEnv
from lerobot_policy_viper.tasks.closed_loop import run_episode

ROOT = Path(__file__).resolve().parents[1]
RIGHT_ARM = slice(7, 13)  # action / state layout: left arm 0-5, left gripper 6, right arm 7-12, right gripper 13
ARMS = {"left": slice(0, 6), "right": RIGHT_ARM}
STEP_MOVES = 2e-3  # rad: an expert step at least this long (per arm) counts in `step_share`
STILL = 1e-4  # rad per step below which an arm counts as still
MOVES = 0.02  # rad from the current command at which a planned arm counts as leaving
TINY_STD = 1e-3


def load(checkpoint: Path):
    policy = ViperPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    return policy.eval(), pre, post


def at_mu(policy, mu: int, ensemble: float | None = None):
    """The same policy executing mu actions per plan (reset rebuilds the action queue for mu), or at
    mu = 1 with ACT's temporal ensembling at coefficient `ensemble`."""
    policy.config.n_action_steps = mu
    policy.temporal_ensembler = None if ensemble is None else ACTTemporalEnsembler(ensemble, policy.config.horizon)
    policy.reset()
    return policy


def observation(states: np.ndarray, env_states: np.ndarray, t: int) -> dict:
    """The env's observation at step t of a demonstration (what `AlohaTaskEnv.observation` gives)."""
    return {"agent_pos": states[t], "environment_state": env_states[t]}


def still_runs(actions: np.ndarray, arm: slice) -> list[tuple[int, int]]:
    """(start, end) of every run of >= 10 steps in which the arm's commanded joints do not move."""
    moving = np.abs(np.diff(actions[:, arm], axis=0)).max(1) > STILL
    runs, start = [], None
    for t, m in enumerate(moving):
        if not m and start is None:
            start = t
        if m and start is not None:
            if t - start >= 10:
                runs.append((start, t))
            start = None
    return runs


def departure_k(plan: np.ndarray, arm: slice) -> int | None:
    """First planned step at which the arm moves MOVES rad from the plan's first command (None: never)."""
    away = np.abs(plan[:, arm] - plan[0, arm]).max(1) > MOVES
    hits = np.flatnonzero(away)
    return int(hits[0]) if hits.size else None


def slope(ts: list[int], ys: list[int]) -> float | None:
    return float(np.polyfit(ts, ys, 1)[0]) if len(ts) >= 3 else None


def step_share(actions: np.ndarray, expert: np.ndarray, joints: np.ndarray) -> dict:
    """Per arm, the median share of the expert's step that the policy's action takes from the
    same joints: (a - q) . (a* - q) / |a* - q|^2 over the steps where |a* - q| >= STEP_MOVES."""
    shares = {}
    for name, arm in ARMS.items():
        mine, theirs = actions[:, arm] - joints[:, arm], expert[:, arm] - joints[:, arm]
        norm2 = (theirs ** 2).sum(1)
        moving = norm2 >= STEP_MOVES ** 2
        share = (mine * theirs).sum(1)[moving] / norm2[moving]
        shares[name] = {"median": float(np.median(share)) if share.size else None, "steps": int(moving.sum())}
    return shares


def step_share_by_stage(actions: np.ndarray, expert: np.ndarray, joints: np.ndarray, stages) -> dict:
    """`step_share` over the steps at each reward stage of the demonstration (its reward at that step)."""
    stages = np.asarray(stages)[: len(actions)]
    return {str(k): step_share(actions[stages == k], expert[stages == k], joints[stages == k])
            for k in np.unique(stages).astype(int)}


def mean_step_by_stage(actions: np.ndarray, joints: np.ndarray, stages) -> dict:
    """Per reward stage (the reward after each step) and arm, the mean step length |a - q| and the steps."""
    stages = np.asarray(stages)[: len(actions)]
    out = {}
    for k in np.unique(stages).astype(int):
        at = stages == k
        out[str(k)] = {name: {"mean": float(np.linalg.norm(actions[at][:, arm] - joints[at][:, arm], axis=1).mean()),
                              "steps": int(at.sum())} for name, arm in ARMS.items()}
    return out


def pace_by_stage(actions: np.ndarray, joints: np.ndarray, stages, demo) -> dict:
    """Closed-loop pace: per stage the episode reached and arm, its mean step length over the
    demonstration's at that stage (None where the demonstration never is at that stage or holds still)."""
    mine = mean_step_by_stage(actions, joints, stages)
    theirs = mean_step_by_stage(demo.actions, demo.states[: len(demo.actions)], demo.rewards)
    return {k: {arm: {"ratio": m[arm]["mean"] / theirs[k][arm]["mean"]
                      if k in theirs and theirs[k][arm]["mean"] > 0 else None, "steps": m[arm]["steps"]}
                for arm in ARMS} for k, m in mine.items()}


@dataclass(frozen=True)
class Goal:
    """Where a task's first object goes against its second: along `axis` of `frame` ("world", or the
    second object's own body frame), within `lateral` metres of it across that axis."""

    frame: str
    axis: int
    lateral: float
    tilt: bool = False  # also the angle between the two objects' x axes (a peg and its socket)


GOALS = {
    "CubeStorage-v0": Goal("world", 2, 0.05),  # down into the container's opening (CubeStorage._inside)
    "StackCube-v0": Goal("world", 2, 0.02),  # down onto the blue cube (StackCube._stacked)
    "Insertion-v0": Goal("body", 0, 0.008, tilt=True),  # along the socket's x: its inner half-width 0.018 less the peg's 0.01
}
GOAL_FIELDS = ("steps", "lateral_min", "along_at_lateral_min", "tilt_deg_at_lateral_min", "within_steps",
               "lateral_last", "along_last")


def rotations(quats: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotation matrices of MuJoCo (w, x, y, z) quaternions."""
    out = np.empty((len(quats), 9))
    for mat, quat in zip(out, quats):
        mujoco.mju_quat2Mat(mat, quat)
    return out.reshape(-1, 3, 3)


def goal_approach_by_stage(env_states: np.ndarray, stages, goal: Goal | None) -> dict | None:
    """Per reward stage the episode is at, where the first object is against the second (each free
    joint's 7 qpos: position, quaternion): steps, the closest lateral offset (max over the two axes
    across the goal's axis, m), the offset along the axis and the tilt there, the steps within the
    goal's lateral tolerance, and the stage's last lateral and along offsets. None without a goal."""
    if goal is None:
        return None
    env_states = np.asarray(env_states)
    offset = env_states[:, 0:3] - env_states[:, 7:10]
    goal_frame = rotations(env_states[:, 10:14]) if goal.frame == "body" or goal.tilt else None
    if goal.frame == "body":
        offset = np.einsum("tji,tj->ti", goal_frame, offset)  # R^T (p - p_goal)
    along, lateral = offset[:, goal.axis], np.abs(np.delete(offset, goal.axis, axis=1)).max(axis=1)
    tilt = None
    if goal.tilt:  # angle between the x axes, either end first
        cos = np.einsum("ti,ti->t", rotations(env_states[:, 3:7])[:, :, 0], goal_frame[:, :, 0])
        tilt = np.degrees(np.arccos(np.clip(np.abs(cos), 0.0, 1.0)))
    stages = np.asarray(stages)[: len(env_states)]
    out = {}
    for k in np.unique(stages):
        at = np.flatnonzero(stages == k)
        closest, last = at[np.argmin(lateral[at])], at[-1]
        out[str(int(k))] = {"steps": int(at.size), "lateral_min": float(lateral[closest]),
                            "along_at_lateral_min": float(along[closest]),
                            "tilt_deg_at_lateral_min": None if tilt is None else float(tilt[closest]),
                            "within_steps": int((lateral[at] < goal.lateral).sum()),
                            "lateral_last": float(lateral[last]), "along_last": float(along[last])}
    return out


def stage_lag(rewards, demo_rewards) -> dict:
    """Per reward stage the demonstration reaches, the episode's first step there minus the demonstration's."""
    def first(r, k):
        hits = np.flatnonzero(np.asarray(r) >= k)
        return int(hits[0]) if hits.size else None

    lags = {}
    for k in range(1, int(np.max(demo_rewards)) + 1):
        mine, theirs = first(rewards, k), first(demo_rewards, k)
        lags[str(k)] = None if mine is None or theirs is None else mine - theirs
    return lags


def open_loop(policy, pre, post, demo) -> dict:
    """Teacher forcing: the demonstration's observations in, the policy's first action against the expert's."""
    policy.reset()
    errors, inputs, actions = [], [], []
    for t in range(len(demo.actions)):
        batch = pre(preprocess_observation(observation(demo.states, demo.env_states, t)))
        inputs.append(torch.cat([batch[OBS_STATE].flatten(), batch[OBS_ENV_STATE].flatten()]).numpy())
        with torch.inference_mode():
            action = post(policy.select_action(batch))[0].numpy()
        actions.append(action)
        errors.append(float(np.abs(action - demo.actions[t]).mean()))
    change = np.linalg.norm(np.diff(np.stack(inputs), axis=0), axis=1)  # per-step input change (normalised)
    joints, actions = demo.states[: len(demo.actions)], np.stack(actions)
    return {"action_l1": errors, "input_change": change.tolist(),
            "step_share": step_share(actions, demo.actions, joints),
            "step_share_by_stage": step_share_by_stage(actions, demo.actions, joints, demo.rewards)}


def closed_loop(policy, pre, post, demo, task: str, seed: int, max_steps: int) -> dict:
    """The policy's own episode from the demonstration's seed; every plan's actions kept."""
    plans, actions, joints, objects, last = {}, [], [], [], [None]
    env = AlohaTaskEnv(task, obs_type="state")

    def on_action(t, batch, action):
        if policy.last_plan is not last[0]:  # a new plan was made at this step
            plans[t], last[0] = policy.last_plan["action"][0].clone(), policy.last_plan
        actions.append(post(action)[0].numpy())
        joints.append(np.array(env.sim.agent_pos, dtype=np.float64))  # q_t, before the action is applied
        objects.append(env.sim.object_qpos)  # as the demonstration's env_states: before the action

    episode = run_episode(policy, pre, post, env, seed, max_steps=max_steps, on_action=on_action)
    steps = sorted(plans)
    consistency = [float((plans[a][1:] - plans[b][:-1]).abs().mean()) for a, b in zip(steps, steps[1:])
                   if b == a + 1]
    l1 = [float(np.abs(a - demo.actions[t]).mean()) for t, a in enumerate(actions) if t < len(demo.actions)]
    return {"success": episode.success, "steps": episode.steps, "max_reward": episode.max_reward,
            "success_by_400": episode.success and episode.steps <= 400, "action_l1": l1,
            "stage_lag": stage_lag(episode.rewards, demo.rewards),
            "pace_by_stage": pace_by_stage(np.stack(actions), np.stack(joints), episode.rewards, demo),
            "goal_approach_by_stage": goal_approach_by_stage(np.stack(objects), episode.rewards, GOALS.get(task)),
            "plan_consistency": consistency, "plans": {t: post(plans[t]).numpy() for t in steps}}


def departures(plans: dict, pause: tuple[int, int] | None) -> dict:
    """Departure step inside each plan from the right arm's demonstrated stop until 100 steps after it ends."""
    if pause is None:
        return {}
    start, end = pause
    window = [t for t in sorted(plans) if start <= t <= end + 100]
    ks = {t: departure_k(plans[t], RIGHT_ARM) for t in window}
    leaving = [(t, k) for t, k in ks.items() if k is not None]
    return {"window": [start, end + 100], "departure_k": {str(t): k for t, k in ks.items()},
            "planned_departure_slope": slope([t for t, _ in leaving], [t + k for t, k in leaving]),
            "plans_that_never_leave": sum(k is None for k in ks.values()), "plans": len(ks)}


def normalisation_report(policy_dir: Path) -> dict:
    """Dimensions with a tiny standard deviation in the checkpoint's normalisation statistics."""
    from safetensors.torch import load_file

    tiny = {}
    for f in sorted(policy_dir.glob("policy_preprocessor_step_*.safetensors")):
        for key, value in load_file(str(f)).items():
            if key.endswith(".std"):
                idx = torch.nonzero(value.flatten() < TINY_STD).flatten().tolist()
                if idx:
                    tiny[key] = {"dims": idx, "std": [float(value.flatten()[i]) for i in idx]}
    return tiny


def plain(value):
    """The results as JSON values: numpy values as lists and numbers, floats to 5 digits (the
    per-step series are most of the file)."""
    if isinstance(value, np.ndarray | np.generic):
        value = value.tolist()
    if isinstance(value, float):
        return round(value, 5)
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    return value


def relative(path: Path) -> str:
    """A path as the results name it: relative to the project where it lies inside it."""
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def mode_key(mu: int, ensemble: float | None) -> str:
    return f"{mu}e" if ensemble is not None else str(mu)


def median_lags(lags: list[dict]) -> dict:
    """Per stage, the median lag over the episodes that reached it and how many did."""
    stages = sorted({k for lag in lags for k in lag}, key=int)
    out = {}
    for k in stages:
        reached = [lag[k] for lag in lags if lag.get(k) is not None]
        out[k] = {"median": statistics.median(reached) if reached else None, "reached": len(reached)}
    return out


def median_by_stage(per_seed: list[dict], field: str) -> dict:
    """Per stage and arm, the median over seeds of `field` in {stage: {arm: {field: value}}} (None skipped)."""
    values = {}
    for stages in per_seed:
        for k, arms in stages.items():
            for arm, v in arms.items():
                if v[field] is not None:
                    values.setdefault(k, {}).setdefault(arm, []).append(v[field])
    return {k: {arm: statistics.median(v) for arm, v in arms.items()} for k, arms in sorted(values.items())}


def median_goal_approach(per_seed: list[dict | None]) -> dict | None:
    """Per stage and field of `goal_approach_by_stage`, the median over the seeds at that stage."""
    per_seed = [a for a in per_seed if a is not None]
    if not per_seed:
        return None
    def median(values):
        values = [v for v in values if v is not None]
        return statistics.median(values) if values else None

    return {k: {field: median(a[k][field] for a in per_seed if k in a) for field in GOAL_FIELDS}
            | {"episodes": sum(k in a for a in per_seed)}
            for k in sorted({k for a in per_seed for k in a}, key=int)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", type=Path, required=True, help="a state-track pretrained_model folder")
    ap.add_argument("--task", required=True)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=100_000, help="held-out seeds: the benchmark's 100000+")
    ap.add_argument("--mu", type=int, nargs="+", default=[1, 5, 50])
    ap.add_argument("--ensemble", type=float, default=None, metavar="M",
                    help="also run mu = 1 with ACT's temporal ensembling at this coefficient (key \"1e\")")
    ap.add_argument("--max-steps", type=int, default=600)
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    if not (args.checkpoint / "config.json").is_file():
        sys.exit(f"--checkpoint {args.checkpoint}: no config.json (pass a pretrained_model folder)")
    out = args.out or ROOT / "benchmarks" / "results" / "replanning" / f"{args.task}.json"
    env = AlohaTaskEnv(args.task, obs_type="state")
    per_seed = []
    modes = [(mu, None) for mu in args.mu] + ([(1, args.ensemble)] if args.ensemble is not None else [])
    policy, pre, post = load(args.checkpoint)  # loaded once; every episode starts from reset()
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        demo = record_episode(env, seed)
        if not demo.success:
            continue
        pauses = still_runs(demo.actions, RIGHT_ARM)
        long_pause = max(pauses, key=lambda r: r[1] - r[0]) if pauses else None
        row = {"seed": seed, "right_arm_pauses": pauses, "open_loop": open_loop(at_mu(policy, 1), pre, post, demo),
               "demo_goal_approach_by_stage": goal_approach_by_stage(demo.env_states, demo.rewards, GOALS.get(args.task)),
               "mu": {}}
        change = np.asarray(row["open_loop"]["input_change"])
        if long_pause:
            inside = change[long_pause[0]:long_pause[1]]
            row["input_change_in_pause"] = {"median": float(np.median(inside)), "min": float(inside.min()),
                                            "median_elsewhere": float(np.median(np.delete(change, range(*long_pause))))}
        for mu, ensemble in modes:
            run = closed_loop(at_mu(policy, mu, ensemble), pre, post, demo, args.task, seed, args.max_steps)
            run["departures"] = departures(run.pop("plans"), long_pause) if (mu, ensemble) == (1, None) else {}
            row["mu"][mode_key(mu, ensemble)] = run
        per_seed.append(row)
        print(seed, {mu: (r["success_by_400"], r["success"], r["steps"], r["stage_lag"]) for mu, r in row["mu"].items()},
              flush=True)
    summary = {}
    for mu in (mode_key(*m) for m in modes):
        runs = [r["mu"][mu] for r in per_seed]
        summary[mu] = {"success_by_400": sum(r["success_by_400"] for r in runs),
                       f"success_by_{args.max_steps}": sum(r["success"] for r in runs), "episodes": len(runs),
                       "closed_loop_action_l1": statistics.mean(statistics.mean(r["action_l1"]) for r in runs),
                       "stage_lag_median": median_lags([r["stage_lag"] for r in runs])}
        summary[mu]["pace_by_stage_median"] = median_by_stage([r["pace_by_stage"] for r in runs], "ratio")
        summary[mu]["goal_approach_by_stage_median"] = {
            outcome: median_goal_approach([r["goal_approach_by_stage"] for r in runs if r["success_by_400"] == ok])
            for outcome, ok in (("succeeded_by_400", True), ("failed_by_400", False))}
        if mu == "1":
            slopes = [r["departures"].get("planned_departure_slope") for r in runs]
            summary[mu]["planned_departure_slope_median"] = statistics.median(s for s in slopes if s is not None) \
                if any(s is not None for s in slopes) else None
            summary[mu]["plan_consistency_mean"] = statistics.mean(statistics.mean(r["plan_consistency"]) for r in runs
                                                                   if r["plan_consistency"])
    summary["open_loop_action_l1"] = statistics.mean(statistics.mean(r["open_loop"]["action_l1"]) for r in per_seed)
    shares = {arm: [v for r in per_seed if (v := r["open_loop"]["step_share"][arm]["median"]) is not None] for arm in ARMS}
    summary["open_loop_step_share_median"] = {arm: statistics.median(v) if v else None for arm, v in shares.items()}
    summary["open_loop_step_share_by_stage_median"] = median_by_stage(
        [r["open_loop"]["step_share_by_stage"] for r in per_seed], "median")
    summary["demo_goal_approach_by_stage_median"] = median_goal_approach(
        [r["demo_goal_approach_by_stage"] for r in per_seed])
    line = {"time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), "machine": machine(),
            "cpu": cpu_key(machine_info()), "commit": commit(), "note": args.note,
            "command": "benchmarks/diagnose_replanning.py " + " ".join(sys.argv[1:]), "task": args.task,
            "checkpoint": relative(args.checkpoint), "summary": summary,
            "tiny_std_dims": normalisation_report(args.checkpoint), "seeds": per_seed}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(plain(line), separators=(",", ":")))  # compact: the series are long
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
