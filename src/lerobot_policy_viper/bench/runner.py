"""Running cells: record (or reuse) the demonstrations, train with `lerobot-train` for the cell's
wall-clock budget with checkpoints at fixed spacing, evaluate the checkpoint nearest each mark
with `lerobot-eval` in every inference mode, and append the finished cell to the results file.

Everything resumes: an interrupted training continues with `lerobot-train --resume=true`, an
evaluation whose `eval_info.json` exists is not run again, and a cell already in the results file
(JSONL, one line per finished cell) is skipped, unless its row was trained on an older version of
the task's scripted demonstrations (`demos.scripted.SCRIPT_VERSIONS`): then the data is recorded
again and the cell reruns, its old row kept as superseded.
"""

import json
import math
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

from ..demos.scripted import SCRIPT_VERSIONS
from ..tasks.recording import Recording
from ..tasks.tasks import MAX_REWARD
from .grid import DEMOS, EVAL_EPISODES, EVAL_SEED, Cell
from .machine import cpu_key, machine, machine_info
from .stats import wilson

BIN = Path(sys.executable).parent


def env_vars() -> dict:
    return {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl", "TOKENIZERS_PARALLELISM": "false"}


def data_dir(out: Path, task: str, track) -> Path:
    size = "state" if track.image_size is None else "cam{}x{}".format(*track.image_size)
    return out / "data" / f"{task}_{size}"


# The recorder gives the same dataset whatever the number of workers (tested), so use the cores:
# with one worker a 96x128 Transfer Cube recording took ~15 s per episode here, with two a 96x128
# Insertion one 6.5 s (50 demos in 6.3 min, probe 0.375 s, nothing else running; 2026-12-16).
RECORD_WORKERS = min(2, os.cpu_count() or 1)


def script_version(data: Path) -> int:
    """The scripted demonstrations' version a recording was made with."""
    return Recording.read(data).script_version


def is_current(row: dict) -> bool:
    """Whether a results row was trained on the task's current scripted demonstrations."""
    return row.get("script_version", 1) == SCRIPT_VERSIONS[row["task"]]


def record(out: Path, cell: Cell, log, demos: int = DEMOS) -> Path:
    """The cell's demonstrations (recorded once per task and track, then reused while their
    scripted version is the task's current one)."""
    root = data_dir(out, cell.task, cell.track_spec)
    if (root / "meta" / "info.json").is_file():
        if script_version(root) == SCRIPT_VERSIONS[cell.task]:
            return root
        # Older demonstrations: every model trained on them (any policy, this task and track) is stale.
        shutil.rmtree(out / "runs" / cell.task / cell.track, ignore_errors=True)
    size = "none" if cell.track_spec.image_size is None else "{}x{}".format(*cell.track_spec.image_size)
    _run([BIN / "viper-record", "--task", cell.task, "--episodes", str(demos), "--root", root, "--image-size", size,
          "--seed", "0", "--workers", str(RECORD_WORKERS), "--overwrite"], log)
    return root


def _run(cmd, log) -> None:
    proc = subprocess.run([str(c) for c in cmd], stdout=log, stderr=subprocess.STDOUT, env=env_vars())
    if proc.returncode:
        raise RuntimeError(f"{Path(str(cmd[0])).name} failed with exit code {proc.returncode}; see {log.name}")


class Training:
    """One cell's lerobot-train run, with the wall-clock time at which each checkpoint appeared."""

    def __init__(self, out: Path, cell: Cell):
        self.cell = cell
        self.dir = out / "runs" / cell.train_key
        self.times_file = self.dir / "checkpoint_times.json"
        spec, track = cell.spec, cell.track_spec
        self.save_every = max(1, round(track.save_min * 60 / spec.s_per_step[cell.track]))
        budget_steps = self.save_every * math.ceil(cell.budget / track.save_min)
        self.total_steps = self.save_every * math.ceil(budget_steps * spec.step_headroom / self.save_every)

    @property
    def times(self) -> dict[str, float]:
        return json.loads(self.times_file.read_text()) if self.times_file.is_file() else {}

    def done(self) -> bool:
        times = self.times
        return bool(times) and (max(map(int, times)) >= self.total_steps or max(times.values()) >= self.cell.budget * 60)

    def probe(self) -> dict:
        """The day's speed (`step_probe`: a ResNet-18 step and one camera training step of Viper
        and of ACT) as this training first started: measured and kept beside the run when no
        checkpoint exists yet, read back when the training resumes in a later start, so a cell
        that spans sessions records the speed its training ran at, not that of the start that
        evaluated it. A run kept from before the step probes existed reads {"resnet18_s": ...};
        one from before the file existed is measured now."""
        from .probe import step_probe  # imports torch, which a dry run does not need

        kept, resuming = self.dir / "probe_s.json", self._last_config().is_file()
        if resuming and kept.is_file():
            value = json.loads(kept.read_text())
            return value if isinstance(value, dict) else {"resnet18_s": value}
        probes = {**step_probe(), "cpu": cpu_key(machine_info())}
        if not resuming:
            self.dir.mkdir(parents=True, exist_ok=True)
            kept.write_text(json.dumps(probes))
        return probes

    def _last_config(self) -> Path:
        return self.dir / "train" / "checkpoints" / "last" / "pretrained_model" / "train_config.json"

    def checkpoint(self, step: int) -> Path:
        return self.dir / "train" / "checkpoints" / f"{step:06d}" / "pretrained_model"

    def run(self, data: Path, log, lr: float | None = None) -> None:
        if self.done():
            return
        self.dir.mkdir(parents=True, exist_ok=True)
        last = self._last_config()
        times = self.times
        if last.is_file():
            cmd = [BIN / "lerobot-train", f"--config_path={last}", "--resume=true"]
        else:
            shutil.rmtree(self.dir / "train", ignore_errors=True)
            times = {}
            cmd = [BIN / "lerobot-train", *self.cell.train_flags(lr), f"--dataset.root={data}",
                   "--dataset.repo_id=local/viper_aloha", f"--output_dir={self.dir / 'train'}",
                   f"--steps={self.total_steps}", f"--save_freq={self.save_every}"]
        (self.dir / "command.txt").open("a").write(" ".join(map(str, cmd)) + "\n")
        offset, start = max(times.values(), default=0.0), time.perf_counter()
        proc = subprocess.Popen([str(c) for c in cmd], stdout=log, stderr=subprocess.STDOUT, env=env_vars())
        while proc.poll() is None:
            time.sleep(5)
            self._note(times, offset, start)
            if self.done():  # the budget's last checkpoint is written
                proc.terminate()
                proc.wait()
                break
        else:
            self._note(times, offset, start)
            if proc.returncode:
                raise RuntimeError(f"lerobot-train failed with exit code {proc.returncode}; see {log.name}")
        self._warn_if_out_of_steps(log)

    def _warn_if_out_of_steps(self, log) -> None:
        """Say so when `--steps` ran out before the wall-clock budget: the calibration was too slow."""
        trained_min = max(self.times.values(), default=0.0) / 60
        if self.cell.spec.step_headroom > 1 and trained_min < self.cell.budget - self.cell.track_spec.save_min:
            msg = (f"warning: {self.cell.key} ran out of its {self.total_steps} steps after {trained_min:.1f} of its "
                   f"{self.cell.budget:g} min: its s_per_step ({self.cell.spec.s_per_step[self.cell.track]}) is too "
                   f"high for this machine; the last checkpoint stands for the budget's marks")
            print(msg, file=sys.stderr)
            log.write((msg + "\n").encode())

    def _note(self, times: dict, offset: float, start: float) -> None:
        ckpts = self.dir / "train" / "checkpoints"
        if not ckpts.is_dir():
            return
        for d in ckpts.iterdir():
            if d.name.isdigit() and str(int(d.name)) not in times and (d / "training_state").is_dir():
                times[str(int(d.name))] = round(offset + time.perf_counter() - start, 1)
                self.times_file.write_text(json.dumps(times, indent=1))

    def nearest(self, mark_min: float) -> int:
        times = self.times
        return min(map(int, times), key=lambda s: abs(times[str(s)] / 60 - mark_min))


def evaluate(out: Path, cell: Cell, training: Training, data: Path, log, episodes: int = EVAL_EPISODES,
             batch_size: int = 10) -> list[dict]:
    """lerobot-eval of the checkpoint nearest each mark, in each inference mode of the policy."""
    return [{"mode": mode, "mark_min": mark,
             **evaluate_checkpoint(out, cell, training, training.nearest(mark), mode, data, log, episodes, batch_size)}
            for mark in cell.marks for mode in cell.eval_modes]


def evaluate_checkpoint(out: Path, cell: Cell, training: Training, step: int, mode: str, data: Path, log,
                        episodes: int = EVAL_EPISODES, batch_size: int = 10) -> dict:
    """lerobot-eval of one checkpoint in one inference mode, on the held-out seeds (reused from
    disk if that evaluation has run before, with the wall-clock seconds it took then)."""
    dest = out / "runs" / cell.key / "eval" / f"{step:06d}_{mode}"
    info_file, wall_file = dest / "eval_info.json", dest / "eval_wall_s.json"
    if not info_file.is_file():
        shutil.rmtree(dest, ignore_errors=True)
        start = time.perf_counter()
        _run([BIN / "lerobot-eval", f"--policy.path={training.checkpoint(step)}", "--policy.device=cpu",
              *cell.eval_modes[mode], "--env.type=viper_aloha", f"--env.task={cell.task}",
              f"--env.obs_type={cell.track_spec.obs_type}", f"--env.recording={data}",
              f"--eval.n_episodes={episodes}", f"--eval.batch_size={batch_size}",
              "--eval.use_async_envs=false", f"--seed={EVAL_SEED}", f"--output_dir={dest}"], log)
        wall_file.write_text(json.dumps(round(time.perf_counter() - start)))
    info = json.loads(info_file.read_text())
    agg = info["overall"]
    n = agg["n_episodes"]
    k = round(agg["pc_success"] * n / 100)
    return {"step": step, "train_min": round(training.times[str(step)] / 60, 2), "successes": k, "episodes": n,
            "success_pct": round(100 * k / n, 1), "wilson95_pct": wilson(k, n),
            "avg_max_reward": agg.get("avg_max_reward"), "stage_counts": stage_counts(info),
            "eval_wall_s": json.loads(wall_file.read_text()) if wall_file.is_file() else None}


def checkpoint_curve(out: Path, cell: Cell, curves: Path, note: str, episodes: int = EVAL_EPISODES,
                     batch_size: int = 10, steps: list[int] | None = None, all_modes: bool = False) -> list[dict]:
    """Every saved checkpoint of a trained cell (or only `steps`), in the policy's first inference mode
    (or every mode), on the same held-out seeds: how far success moves between neighbouring
    checkpoints, i.e. the noise of a figure read off one checkpoint; with `steps`, the checkpoints at
    the step counts that another cell's marks reached (a comparison across CPU models at equal steps).
    One line per evaluation is appended to `curves` (JSONL) as it finishes; evaluations already there,
    or on disk (the marks'), are not run again."""
    training = Training(out, cell)
    if not training.times:
        raise FileNotFoundError(f"no trained checkpoints for {cell.key} under {training.dir}")
    saved = sorted(map(int, training.times))
    if steps is not None and (missing := sorted(set(steps) - set(saved))):
        raise ValueError(f"{cell.key} has no saved checkpoint at step(s) {missing}; it saved every "
                         f"{training.save_every} steps, {saved[0]}..{saved[-1]}")
    modes = list(cell.eval_modes) if all_modes else [next(iter(cell.eval_modes))]
    done = {(r["cell"], r["mode"], r["step"]) for r in read_jsonl(curves)}
    data = data_dir(out, cell.task, cell.track_spec)
    lines, where = [], {"eval_seed": EVAL_SEED, "note": note, "machine": machine(),
                        "cpu": cpu_key(machine_info()), "commit": commit()}
    (out / "logs").mkdir(parents=True, exist_ok=True)
    with open(out / "logs" / (cell.key.replace("/", "__") + ".log"), "ab") as log:
        for step in sorted(set(steps)) if steps is not None else saved:
            for mode in modes:
                if (cell.key, mode, step) in done:
                    continue
                row = {"cell": cell.key, "mode": mode,
                       **evaluate_checkpoint(out, cell, training, step, mode, data, log, episodes, batch_size), **where}
                append_jsonl(curves, row)
                lines.append(row)
    return lines


def read_jsonl(path: Path) -> list[dict]:
    """The lines of a JSONL file ([] if there is none)."""
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.is_file() else []


def append_jsonl(path: Path, line: dict) -> None:
    """One line appended to a JSONL file (cell by cell, so an interrupted run keeps what finished)."""
    with open(path, "a") as f:
        f.write(json.dumps(line) + "\n")


def stage_counts(info: dict) -> list[int]:
    """Episodes per highest reward stage reached (index 0..MAX_REWARD; the last is success), from
    `eval_info.json`'s per-episode max rewards: how far the failed episodes got."""
    counts = [0] * (MAX_REWARD + 1)
    for task in info["per_task"]:
        for reward in task["metrics"]["max_rewards"]:
            counts[int(reward)] += 1
    return counts


def finished_cells(results: Path) -> set[str]:
    """The cells with a row on the current demonstrations (older rows stay in the file, superseded)."""
    return {row["cell"] for row in read_jsonl(results) if is_current(row)}


def measured_eval_min(results: Path) -> dict[tuple[str, str, str], float]:
    """Mean minutes per evaluation of each (policy, track, mode) over the finished cells."""
    minutes: dict[tuple[str, str, str], list[float]] = {}
    for row in read_jsonl(results):
        for e in row["evals"]:
            if e.get("eval_wall_s"):  # None: not recorded (an evaluation reused from before it was)
                minutes.setdefault((row["policy"], row["track"], e["mode"]), []).append(e["eval_wall_s"] / 60)
    return {key: sum(m) / len(m) for key, m in minutes.items()}


def best_lrs(results: Path) -> dict[str, float]:
    """Per policy, the lr-search value with the highest success at its budget (ties: the higher
    mean max reward); every policy gets the same search, on the same task and budget."""
    best = {}
    for row in read_jsonl(results):
        if row["lr"] is None:
            continue
        e = max(row["evals"], key=lambda e: e["mark_min"])
        score = (e["success_pct"], e["avg_max_reward"] or 0.0)
        if row["policy"] not in best or score > best[row["policy"]][0]:
            best[row["policy"]] = (score, row["lr"])
    return {policy: lr for policy, (_, lr) in best.items()}


def run_cell(out: Path, cell: Cell, results: Path, note: str, lr: float | None = None, demos: int = DEMOS,
             episodes: int = EVAL_EPISODES, eval_batch: int = 10) -> dict:
    """Record, train (at `lr`, the lr search's choice, if given), evaluate one cell and append it
    to `results`; returns its line."""
    (out / "logs").mkdir(parents=True, exist_ok=True)
    with open(out / "logs" / (cell.key.replace("/", "__") + ".log"), "ab") as log:
        data = record(out, cell, log, demos)
        training = Training(out, cell)
        probes = training.probe()  # the day's speed as the training started, beside its s/step
        training.run(data, log, lr)
        evals = evaluate(out, cell, training, data, log, episodes, eval_batch)
    times = training.times
    last = max(map(int, times))
    config = json.loads((training.checkpoint(last) / "config.json").read_text())
    row = {"cell": cell.key, "task": cell.task, "policy": cell.policy, "track": cell.track, "seed": cell.seed,
           "lr": cell.lr, "lr_from_search": lr, "budget_min": cell.budget, "train_steps": last, "train_s": times[str(last)],
           "s_per_step": round(times[str(last)] / last, 3),
           "samples_per_s": round(last * config_batch(training) / times[str(last)], 2),
           "probe_s": probes["resnet18_s"], "probe_steps": probes,
           "policy_type": config.get("type"), "evals": evals, "eval_seed": EVAL_SEED,
           "script_version": script_version(data), "note": note,
           "machine": machine(), "cpu": cpu_key(machine_info()), "commit": commit()}
    append_jsonl(results, row)
    return row


METERS = re.compile(rb"updt_s:([0-9.]+) data_s:([0-9.]+)")


def logged_meters(output: bytes) -> list[tuple[float, float]]:
    """(updt_s, data_s) of every log window in a lerobot-train's output after the first (warm-up)."""
    return [(float(u), float(d)) for u, d in METERS.findall(output)][1:]


def commit() -> str | None:
    """The project's git commit the cell finished at, "-dirty" with uncommitted changes (None
    outside a checkout)."""
    proc = subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=7"], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parent)
    if proc.returncode != 0:
        return None
    return proc.stdout.strip() or None


def config_batch(training: Training) -> int:
    cfg = json.loads((training.dir / "train" / "checkpoints" / "last" / "pretrained_model" / "train_config.json").read_text())
    return int(cfg["batch_size"])
