"""The stability study's evidence in one command: the stability suite on the state-track Viper checkpoints of
`viper-bench` (all four tasks), with the controls that must fail, then the runtime monitor as a
failure predictor.

    .venv/bin/python benchmarks/stability_suite.py --dry-run      # what would run, and what is missing
    .venv/bin/python benchmarks/stability_suite.py [--tasks TransferCube-v0 ...] [--seeds 10] [--mu 1 5]

Per task it takes the bench cell `<task>/state/viper/seed0` (`viper-bench run --grid state`), its
checkpoint nearest the 20-minute mark and its recorded demonstrations; the "early" control is
the same configuration trained for 50 steps only (`lerobot-train`, the cell's own flags and
learning rate, into `outputs/stability_suite/early/<task>`). Then it runs the real command lines:
`viper-stability suite` (push, joints, gripper x seeds x mu, policies trained / early / noise)
and `viper-stability monitor` (unperturbed and each kind, `--monitor-seeds` each, on Transfer
Cube). Results are appended case by case to committed JSONL files under `benchmarks/results/`, so
an interrupted run resumes, from a fresh clone too; checkpoint paths are relative to the project.
"""

import argparse
import os
import shlex
import subprocess
import sys
from pathlib import Path

from lerobot_policy_viper.bench.grid import Cell
from lerobot_policy_viper.bench.runner import BIN, Training, best_lrs, data_dir, env_vars
from lerobot_policy_viper.tasks.tasks import TASKS

ROOT = Path(__file__).resolve().parents[1]
BENCH_OUT = Path("outputs/bench")
BENCH_RESULTS = Path("benchmarks/results/bench/results.jsonl")
OUT = Path("outputs/stability_suite")
SUITE_RESULTS = Path("benchmarks/results/stability_suite/results.jsonl")
MONITOR_RESULTS = Path("benchmarks/results/stability_monitor/episodes.jsonl")
EARLY_STEPS = 50
MARK_MIN = 20


def trained_checkpoint(task: str, bench_out: Path) -> tuple[Path, Path] | None:
    """(checkpoint nearest the 20-minute mark, demonstrations) of the task's bench cell, or None."""
    cell = Cell(task, "viper", "state")
    training = Training(bench_out, cell)
    if not training.done():
        return None
    return training.checkpoint(training.nearest(MARK_MIN)), data_dir(bench_out, task, cell.track_spec)


def early_checkpoint(task: str, data: Path, lr: float | None, dry_run: bool) -> Path:
    """The task's 50-step control, trained once with the bench cell's flags and learning rate."""
    out = OUT / "early" / task
    ckpt = out / "checkpoints" / f"{EARLY_STEPS:06d}" / "pretrained_model"
    if ckpt.is_dir() or dry_run:
        return ckpt
    cell = Cell(task, "viper", "state")
    cmd = [BIN / "lerobot-train", *cell.train_flags(lr), f"--dataset.root={data}", "--dataset.repo_id=local/viper_aloha",
           f"--output_dir={out}", f"--steps={EARLY_STEPS}", f"--save_freq={EARLY_STEPS}"]
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.parent / f"{task}.log", "wb") as log:
        subprocess.run([str(c) for c in cmd], stdout=log, stderr=subprocess.STDOUT, env=env_vars(), check=True)
    return ckpt


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--mu", type=int, nargs="+", default=[1, 5])
    ap.add_argument("--monitor-task", default="TransferCube-v0", choices=list(TASKS))
    ap.add_argument("--monitor-seeds", type=int, default=25, help="episodes per kind (none, push, joints, gripper)")
    ap.add_argument("--skip-monitor", action="store_true")
    ap.add_argument("--dry-run", action="store_true", help="print the checkpoints and commands, run nothing")
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    ap.add_argument("--bench-out", type=Path, default=BENCH_OUT, help="viper-bench's --out")
    ap.add_argument("--bench-results", type=Path, default=BENCH_RESULTS, help="viper-bench's --results")
    ap.add_argument("--suite-results", type=Path, default=SUITE_RESULTS, help="cases (JSONL); the report goes beside it")
    ap.add_argument("--monitor-results", type=Path, default=MONITOR_RESULTS, help="episodes (JSONL); report beside")
    args = ap.parse_args(argv)
    os.chdir(ROOT)  # every path here, and every path recorded, is relative to the project

    found = {task: trained_checkpoint(task, args.bench_out) for task in args.tasks}
    missing = [task for task, pair in found.items() if pair is None]
    for task in missing:
        print(f"{task}: no finished state-track Viper cell yet; run "
              f".venv/bin/viper-bench run --grid state --only {task}/state/viper", file=sys.stderr)
    ready = {task: pair for task, pair in found.items() if pair is not None}
    if not ready:
        return 2
    from lerobot_policy_viper.stability.analysis import SUDDEN_KINDS  # the suite's default kinds
    from lerobot_policy_viper.stability.suite import POLICIES, cases, finished, held_out_seeds, unperturbed_episodes

    suite = [BIN / "viper-stability", "suite", "--policies", *POLICIES, "--seeds", str(args.seeds),
             "--mu", *map(str, args.mu), "--results", args.suite_results, "--dest", args.suite_results.parent,
             "--note", args.note]
    lr = best_lrs(args.bench_results).get("viper")  # the bench cells' learning rate (the lr search's choice)
    for task, (ckpt, data) in ready.items():
        early = early_checkpoint(task, data, lr, args.dry_run)
        suite += ["--checkpoint", f"{task}={ckpt}", "--dataset", f"{task}={data}", "--early-checkpoint", f"{task}={early}"]
    todo = [c for c in cases(list(ready), list(SUDDEN_KINDS), held_out_seeds(args.seeds), args.mu, list(POLICIES))
            if c.key not in finished(args.suite_results)]
    print(f"suite: {len(todo)} cases to run ({len(todo) + len(unperturbed_episodes(todo))} episodes with the "
          "unperturbed ones) "
          f"on {', '.join(ready)}", flush=True)
    commands = [suite]
    if not args.skip_monitor and args.monitor_task in ready:
        ckpt, data = ready[args.monitor_task]
        commands.append([BIN / "viper-stability", "monitor", "--checkpoint", ckpt, "--task", args.monitor_task,
                         "--dataset", data, "--seeds", str(args.monitor_seeds), "--results", args.monitor_results,
                         "--dest", args.monitor_results.parent, "--note", args.note])
    for cmd in commands:
        text = shlex.join(map(str, cmd)).replace(f"{BIN}/", ".venv/bin/")
        print(text, flush=True)
        if not args.dry_run:
            subprocess.run([str(c) for c in cmd], env=env_vars(), check=True)
    return 0 if not missing else 1


if __name__ == "__main__":
    sys.exit(main())
