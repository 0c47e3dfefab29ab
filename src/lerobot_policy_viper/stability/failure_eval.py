"""Does the failure monitor warn before an episode fails? Record episodes with its signals, label
when each failure became certain, fit the combination on training seeds and score it on
held-out seeds against the elapsed-time rule and a random rule.

Failure step (`failure_step`): a failed episode's stage reward stops rising at some step and never
rises again (the task's reward is its stage: grasped, lifted, placed, ...); from the step after
that last rise the episode stalls until the step limit. That step, not the step limit, is what a
warning must precede: lead = failure step - alarm step (positive: warned before it stalled).

Certain failure step (`certain_failure_step`, on the scored seeds' failures): a stall is not yet a
certain failure if restarting the policy there (histories cleared, the simulation as it was)
still succeeds, and a failure may be certain before the reward's last rise. Restarts on a grid of
`RESTART_EVERY` steps through the failure step find the first step after the last restart that
still succeeds; the lead against it is reported beside the lead against the failure step. A
drift's failures are labelled by repairs instead (the episode run again with the drift removed at
step t, every `REPAIR_EVERY` steps): a restart can fail by itself mid-episode.

Scores, on held-out episodes only:
- AUROC at step t of "this episode will fail", among the episodes still running at t, for the
  combination's score and for each signal's running maximum alone, and for the elapsed rule
  (whose score, t itself, is the same for every running episode: its AUROC at a fixed t is 0.5;
  it separates only through which episodes are still running, which is why it is scored as a rule);
- at the threshold fitted for `false_alarm_target` false alarms on the training seeds (the
  monitor's constant, and beside it a curve over the step, `threshold_by_step`): the
  held-out false-alarm rate, recall and median lead; the same for the elapsed rule (alarm at the
  step T that gives the target on the training seeds) and a random rule (alarm at a uniformly
  random re-plan with the probability that gives the target).
"""

import gzip
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..bench.machine import machine
from ..tasks.closed_loop import run_episode
from ..tasks.constants import EPISODE_STEPS
from .analysis import dataset_env, load_viper
from .failure_monitor import REFERENCE_STRIDE, SIGNALS, SIGNALS_V1, Combination, attach, features, fit_combination
from .reference import Demonstrations
from .suite import perturbation


def failure_step(rewards: list[float], success: bool) -> int | None:
    """The step after the last rise of the stage reward of a failed episode (0 if it never rose);
    None for a success."""
    if success:
        return None
    best, last_rise = 0.0, -1
    for t, r in enumerate(rewards):
        if r > best:
            best, last_rise = r, t
    return last_rise + 1


def _hooks(kind: str, perturb_step: int) -> tuple:
    """The closed loop's (perturb, override) hooks for a perturbation kind ("none": no change)."""
    p = None if kind == "none" else perturbation(kind, perturb_step)
    return (lambda t, e: p.apply(e) if p and t == p.step else False), (lambda t, a: p.override(t, a) if p else a)


def split_seeds(seeds, train_fraction: float = 0.5) -> tuple[list[int], list[int]]:
    """(fit, scored): the first `train_fraction` of the sorted seeds fit the combination, the rest are scored."""
    seeds = sorted(seeds)
    n = max(1, int(len(seeds) * train_fraction))
    return seeds[:n], seeds[n:]


RESTART_EVERY = 50  # steps between the restarts that label when a failure became certain
REPAIR_EVERY = 25  # steps between the repairs that label a drift's failure (each a whole episode)
WARNABLE_AFTER = 50  # the goal's lead: a failure certain before this step cannot be warned of that early
GOAL_AUROC, GOAL_LEAD = 0.85, 50  # the goal: AUROC from step WARNABLE_AFTER on, median lead at the target rate


def certain_failure_step(policy, pre, post, env, seed: int, max_steps: int, failure_at: int, perturb=None,
                         override=None, every: int = RESTART_EVERY, perturb_at: int = 0, repair=None) -> dict:
    """When a failed episode could no longer succeed, searched on the grid of steps `failure_at` +
    k * `every` (see `search_certain_step`). Without `repair`: restarts of the policy (its
    histories cleared, the simulation as it was at that step, perturbations as in the episode);
    the episode is replayed to get the simulation states, and `replayed` says whether the replay
    failed at the same step (the policy and the simulation are deterministic, so it should).
    With `repair` (t -> the action hook of the episode with its fault removed at step t): the whole
    episode run again, repaired at t, the policy never restarted (a restart mid-episode can fail by
    itself: the policy never saw histories padded there); `every` is then `REPAIR_EVERY`."""
    start = max(failure_at, perturb_at)  # a reward that stalled before the perturbation: search from it
    if repair is not None:
        return _repair_search(policy, pre, post, env, seed, max_steps, failure_at, start, perturb, override,
                              perturb_at, repair)
    points = {*range(start % every, max_steps, every), perturb_at}
    states = {}

    def snapshot(t, e):
        if t in points:
            states[t] = e.sim.get_state()
        return perturb(t, e) if perturb is not None else False

    replay = run_episode(policy, pre, post, env, seed, max_steps, perturb=snapshot, override=override)
    restarts = 0

    def rescues(t: int) -> bool:
        nonlocal restarts
        if t == 0 or t not in states:  # step 0 is the episode itself; no state: the replay ended before t
            return False
        restarts += 1
        return run_episode(policy, pre, post, env, seed, max_steps, perturb=perturb, override=override,
                           start=(t, states[t])).success

    certain = search_certain_step(start, max_steps, every, rescues, floor=perturb_at)
    replayed = not replay.success and failure_step(replay.rewards, False) == failure_at
    return {"certain_failure_step": certain, "restarts": restarts, "replayed": replayed, "label_method": "restart"}


def _repair_search(policy, pre, post, env, seed, max_steps, failure_at, start, perturb, override, perturb_at,
                   repair) -> dict:
    replay = run_episode(policy, pre, post, env, seed, max_steps, perturb=perturb, override=override)
    runs = 0

    def rescues(t: int) -> bool:
        nonlocal runs
        runs += 1
        return run_episode(policy, pre, post, env, seed, max_steps, perturb=perturb, override=repair(t)).success

    certain = search_certain_step(start, max_steps, REPAIR_EVERY, rescues, floor=perturb_at)
    replayed = not replay.success and failure_step(replay.rewards, False) == failure_at
    return {"certain_failure_step": certain, "restarts": runs, "replayed": replayed, "label_method": "repair"}


def search_certain_step(failure_at: int, max_steps: int, every: int, rescues, floor: int = 0) -> int:
    """The first step of the grid `failure_at` + k * `every` (k of either sign, 0 <= step <
    `max_steps`) from which a restart fails, after the last one that succeeds: walking forward
    from the failure step while restarts succeed (`max_steps` if all do), or, when the restart at
    the failure step fails, backward while they fail (a failure can be certain before the stage
    reward's last rise; 0 if none succeeds, since a restart at step 0 is the episode itself). A
    failing restart is taken to mean that later ones fail too, a succeeding one that earlier ones
    succeed (not checked). `rescues(t)`: whether the restart at step t succeeds. `floor`: no
    earlier label (a perturbation's step: before it nothing had gone wrong yet, and a restart
    before it meets the same perturbation); a walk back that reaches it restarts there too, and
    labels it only if that restart fails (a drift's failure is not certain at its onset just
    because no grid step lies between)."""
    if failure_at < max_steps and rescues(failure_at):
        return next((t for t in range(failure_at + every, max_steps, every) if not rescues(t)), max_steps)
    certain = min(failure_at, max_steps)
    for t in range(certain - every, max(floor, 0), -every):
        if rescues(t):
            return certain
        certain = t
    if floor <= 0 or floor >= certain:
        return min(max(floor, 0), certain)
    return certain if rescues(floor) else floor


def record(checkpoint, task: str, dataset, seeds: list[int], kinds: list[str], perturb_step: int, results: Path,
           label: str, max_steps: int = EPISODE_STEPS, note: str = "", log=print,
           label_seeds: set[int] | None = None) -> Path:
    """Episodes of `checkpoint` with the failure monitor's signals, one JSONL row each, for every
    (task, label, kind, seed) not yet in `results`; kind "none" is unperturbed. The failed
    episodes of `label_seeds` (all seeds if None) also get `certain_failure_step`, including rows
    recorded before without it (the file is rewritten whole)."""
    if Path(results).suffix == ".gz":
        raise ValueError(f"--results {results}: episodes are recorded into a plain .jsonl (gzip it to commit it).")
    done = set()
    if results.is_file():
        done = {(r["task"], r["label"], r["kind"], r["seed"]) for r in map(json.loads, results.read_text().splitlines())}
    policy, pre, post = load_viper(checkpoint)
    monitor = attach(policy, pre, None, demonstrations=Demonstrations.load(dataset).states, episode_steps=max_steps)
    env = dataset_env(task, policy, dataset)
    results.parent.mkdir(parents=True, exist_ok=True)
    reference = reference_file(results, task)  # what a combination fitted on these rows carries for progress_lag
    if not reference.is_file():
        reference.write_text(json.dumps({"stride": REFERENCE_STRIDE, "states": monitor.progress.rows()}))
    try:
        for kind in kinds:
            for seed in seeds:
                if (task, label, kind, seed) in done:
                    continue
                perturb, override = _hooks(kind, perturb_step)
                ep = run_episode(policy, pre, post, env, seed, max_steps, perturb=perturb, override=override)
                row = {"task": task, "label": label, "kind": kind, "seed": seed, "success": ep.success,
                       "steps": ep.steps, "max_steps": max_steps, "failure_step": failure_step(ep.rewards, ep.success),
                       "max_reward": ep.max_reward, "perturb_step": None if kind == "none" else perturb_step,
                       "plan_steps": list(monitor.plan_steps), "signal_names": list(SIGNALS),
                       "signals": np.round(monitor.episode_signals(), 6).tolist(), "checkpoint": str(checkpoint),
                       "note": note, "machine": machine()}
                with open(results, "a") as f:
                    f.write(json.dumps(row) + "\n")
                log(f"{label} {kind} seed {seed}: success={ep.success} steps={ep.steps} failure_step={row['failure_step']}")
        _label_certain_failures(policy, pre, post, env, task, label, perturb_step, results, label_seeds, log)
    finally:
        env.close()
    return results


def read_episodes(results: Path) -> list[dict]:
    """The rows of an episodes file, plain JSONL or gzipped (`.gz`, as committed beside a report)."""
    results = Path(results)
    text = gzip.decompress(results.read_bytes()).decode() if results.suffix == ".gz" else results.read_text()
    return [json.loads(line) for line in text.splitlines()]


def reference_file(results: Path, task: str) -> Path:
    """The `Progress` reference the episodes of `task` in `results` were recorded with."""
    return Path(results).parent / f"reference_{task}.json"


def read_reference(results: Path, task: str) -> dict:
    """`reference_file`'s content, or its gzipped copy's (`.json.gz`, as committed beside a report)."""
    path = reference_file(results, task)
    packed = path.with_name(path.name + ".gz")
    if path.is_file():
        return json.loads(path.read_text())
    if packed.is_file():
        return json.loads(gzip.decompress(packed.read_bytes()))
    raise FileNotFoundError(f"{path}: the progress_lag reference of {task}'s episodes is missing.")


def signal_names(rows: list[dict]) -> tuple[str, ...]:
    """The signals the rows hold (rows recorded before `progress_lag` name none); one set for all."""
    names = {tuple(r.get("signal_names", SIGNALS_V1)) for r in rows}
    if len(names) != 1:
        raise ValueError(f"episodes recorded with different signals {sorted(names)}: record them again into one file.")
    names = names.pop()
    bad = next((r for r in rows if r["signals"] and len(r["signals"][0]) != len(names)), None)
    if bad is not None:
        raise ValueError(f"episode {bad['task']} {bad['label']} {bad['kind']} seed {bad['seed']}: "
                         f"{len(bad['signals'][0])} signals per re-plan, its names say {len(names)} ({names}).")
    return names


def _label_certain_failures(policy, pre, post, env, task, label, perturb_step, results, seeds, log) -> None:
    rows = [json.loads(line) for line in results.read_text().splitlines()]
    todo = [r for r in rows if r["task"] == task and r["label"] == label and not r["success"]
            and "certain_failure_step" not in r and (seeds is None or r["seed"] in seeds)]
    for r in todo:
        perturb, override = _hooks(r["kind"], perturb_step)
        r.update(certain_failure_step(policy, pre, post, env, r["seed"], r.get("max_steps", EPISODE_STEPS),
                                      r["failure_step"], perturb=perturb, override=override,
                                      repair=_repair(r["kind"], perturb_step),
                                      perturb_at=_label_floor(r)))
        log(f"{label} {r['kind']} seed {r['seed']}: failure certain at step {r['certain_failure_step']} "
            f"(failure step {r['failure_step']}, {r['restarts']} {r['label_method']}s, replayed: {r['replayed']})")
        tmp = results.with_suffix(".tmp")  # rewritten whole after each label: a crash loses nothing recorded
        tmp.write_text("".join(json.dumps(row) + "\n" for row in rows))
        tmp.replace(results)


def _repair(kind: str, perturb_step: int):
    """A drift's labels come from repairs, not restarts: t -> the action hook of the episode whose
    drift the operator it warned removed at step t (None for the other kinds: restarts)."""
    if kind != "drift":
        return None
    drift = perturbation(kind, perturb_step)
    return lambda t: (lambda s, a: drift.override(s, a) if s < t else a)


def _label_floor(row: dict) -> int:
    """The earliest step a failure's certain step may be: its perturbation's (0 unperturbed), also
    when its stage reward stopped rising before the perturbation came (nothing had gone wrong yet)."""
    return row.get("perturb_step") or 0


def certain_step(row: dict) -> int:
    """A labelled failure's certain step, never before its perturbation (rows labelled before the
    search stopped there may hold an earlier one)."""
    return max(row["certain_failure_step"], _label_floor(row))


def auroc(scores: np.ndarray, failed: np.ndarray) -> float | None:
    """Area under the ROC curve (the rank statistic; ties count half); None without both classes."""
    scores, failed = np.asarray(scores, dtype=float), np.asarray(failed, dtype=bool)
    pos, neg = scores[failed], scores[~failed]
    if not len(pos) or not len(neg):
        return None
    greater = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(greater / (len(pos) * len(neg)))


def _score_until(row: dict, combo: Combination | None, t: int, signal: int | None = None) -> float:
    """The score at the last re-plan at or before step t: the combination's, or one signal's running max."""
    steps = np.asarray(row["plan_steps"])
    n = int((steps <= t).sum())
    sig = np.asarray(row["signals"])[:max(n, 1)]
    if signal is not None:
        return float(sig[:, signal].max())
    return float(combo.score(features(sig))[-1])


def _alarm_step(row: dict, combo: Combination) -> int | None:
    """The first re-plan step whose score exceeds the combination's threshold (its curve, if it has one)."""
    scores = combo.score(features(np.asarray(row["signals"])))
    steps = np.asarray(row["plan_steps"])
    over = np.flatnonzero(scores > combo.threshold_at(steps))
    return int(steps[over[0]]) if len(over) else None


def _rule_summary(rows: list[dict], alarm_steps: list[int | None]) -> dict:
    fails = [(r, a) for r, a in zip(rows, alarm_steps, strict=True) if not r["success"]]
    succ = [a for r, a in zip(rows, alarm_steps, strict=True) if r["success"]]
    leads = [r["failure_step"] - a for r, a in fails if a is not None]
    # against the step from which the failure was certain (restart labels), where the rows have it
    labelled = [(r, a) for r, a in fails if "certain_failure_step" in r]
    certain = [certain_step(r) - a for r, a in labelled if a is not None]
    # failures that a warning could precede by the goal's lead: certain at step WARNABLE_AFTER or
    # later and not at a perturbation (no monitor of the policy foresees a push)
    warnable = [(r, a) for r, a in labelled
                if certain_step(r) >= WARNABLE_AFTER and certain_step(r) != r.get("perturb_step")]
    warnable_leads = [certain_step(r) - a for r, a in warnable if a is not None]
    return {"false_alarm_rate": round(sum(a is not None for a in succ) / len(succ), 3) if succ else None,
            "recall": round(sum(a is not None for _, a in fails) / len(fails), 3) if fails else None,
            "recall_before_failure_step": round(sum(x > 0 for x in leads) / len(fails), 3) if fails else None,
            "median_lead_steps": float(np.median(leads)) if leads else None,
            "labelled_failures": len(labelled),
            "recall_before_certain": round(sum(x > 0 for x in certain) / len(labelled), 3) if labelled else None,
            "median_lead_certain_steps": float(np.median(certain)) if certain else None,
            "warnable_failures": len(warnable),
            "recall_before_certain_warnable": round(sum(x > 0 for x in warnable_leads) / len(warnable), 3)
            if warnable else None,
            "median_lead_certain_warnable_steps": float(np.median(warnable_leads)) if warnable_leads else None,
            "failures": len(fails), "successes": len(succ)}


def elapsed_threshold(rows: list[dict], target: float) -> int:
    """The smallest step T at which at most `target` of the successes are still running."""
    lengths = sorted(r["steps"] for r in rows if r["success"])
    for t in range(0, EPISODE_STEPS + 1, 5):
        if sum(n > t for n in lengths) <= target * len(lengths):
            return t
    return EPISODE_STEPS


def evaluate(rows: list[dict], train_seeds: set[int], target: float = 0.1, grid: range | None = None,
             rng_seed: int = 0) -> dict:
    """Fit on rows of `train_seeds`, score on the others (see the module docstring); AUROC at every
    25th step of the longest episode unless `grid` says otherwise."""
    grid = range(0, max(r["steps"] for r in rows), 25) if grid is None else grid
    train = [r for r in rows if r["seed"] in train_seeds]
    test = [r for r in rows if r["seed"] not in train_seeds]
    names = signal_names(rows)
    episodes = [{"signals": np.asarray(r["signals"]), "failed": not r["success"], "plan_steps": r["plan_steps"]}
                for r in train]
    # the monitor's constant threshold, and the ablation: the same weights with a curve over the step
    curved = fit_combination(episodes, target, signals=names, by_step=True)
    combo = replace(curved, threshold_curve=None)
    curves = {"combination": {}} | {name: {} for name in names if name != "elapsed"}
    for t in grid:
        running = [r for r in test if r["steps"] > t]
        failed = np.array([not r["success"] for r in running])
        curves["combination"][t] = auroc([_score_until(r, combo, t) for r in running], failed)
        for i, name in enumerate(names):
            if name != "elapsed":
                curves[name][t] = auroc([_score_until(r, None, t, i) for r in running], failed)
    t_elapsed = elapsed_threshold(train, target)
    rng = np.random.default_rng(rng_seed)
    replans = np.mean([len(r["plan_steps"]) for r in train if r["success"]])
    p = 1 - (1 - target) ** (1 / max(replans, 1))  # per re-plan, so that `target` of successes alarm

    def random_alarm(r):
        hits = np.flatnonzero(rng.random(len(r["plan_steps"])) < p)
        return int(r["plan_steps"][hits[0]]) if len(hits) else None

    return {
        "train_episodes": len(train), "test_episodes": len(test), "combination": combo,
        "auroc_by_step": curves,
        "rules": {"combination": _rule_summary(test, [_alarm_step(r, combo) for r in test]),
                  "combination, threshold by step": _rule_summary(test, [_alarm_step(r, curved) for r in test]),
                  f"elapsed (step {t_elapsed})": _rule_summary(test, [t_elapsed if r["steps"] > t_elapsed else None
                                                                      for r in test]),
                  "random": _rule_summary(test, [random_alarm(r) for r in test])},
    }


def task_summary(task: str, result: dict) -> dict:
    """One task's scores against the goal: the combination's AUROC from step `WARNABLE_AFTER` on
    (wherever both outcomes still run), its held-out false alarms and median lead to the step failure
    became certain, and that lead for the elapsed rule."""
    auc = [v for t, v in result["auroc_by_step"]["combination"].items() if t >= WARNABLE_AFTER and v is not None]
    rules = result["rules"]
    combo = rules["combination"]
    elapsed = next(s for name, s in rules.items() if name.startswith("elapsed"))
    lead, elapsed_lead = combo["median_lead_certain_steps"], elapsed["median_lead_certain_steps"]
    met = {"auroc": bool(auc) and min(auc) >= GOAL_AUROC,
           "false_alarms": combo["false_alarm_rate"] is not None and combo["false_alarm_rate"] <= 0.1,
           "lead": lead is not None and lead >= GOAL_LEAD,
           "beats_elapsed": lead is not None and (elapsed_lead is None or lead > elapsed_lead)}
    return {"task": task, "held_out": result["test_episodes"], "failures": combo["failures"],
            "auroc_min": min(auc) if auc else None, "auroc_median": float(np.median(auc)) if auc else None,
            "false_alarm_rate": combo["false_alarm_rate"], "median_lead_certain": lead,
            "warnable": combo["warnable_failures"], "labelled": combo["labelled_failures"],
            "recall_before_certain_warnable": combo["recall_before_certain_warnable"],
            "elapsed_median_lead_certain": elapsed_lead, "goal_met": met}


def summary_table(summaries: list[dict]) -> list[str]:
    """The report's first table: every task against the goal, and the held-out episodes in all."""
    if not summaries:
        return []

    def f(v):
        return "-" if v is None else f"{v:.2f}" if isinstance(v, float) else str(v)

    lines = ["## Against the goal", "",
             f"Goal: AUROC >= {GOAL_AUROC} from step {WARNABLE_AFTER} on, median lead >= {GOAL_LEAD} steps (to the "
             "step failure became certain) at <= 10% held-out false alarms, and more lead than the elapsed rule. "
             f"Warnable: held-out failures certain at step {WARNABLE_AFTER} or later and not at their perturbation "
             f"(no rule can warn of the others {WARNABLE_AFTER} steps ahead).", "",
             "| task | held out (failures) | AUROC from step 50: min / median | false alarms | median lead to certain "
             "| elapsed rule's lead | warnable / labelled | warned before certain (warnable) | goal met |",
             "|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        missed = [k for k, ok in s["goal_met"].items() if not ok]
        lines.append(f"| {s['task']} | {s['held_out']} ({s['failures']}) | {f(s['auroc_min'])} / {f(s['auroc_median'])} "
                     f"| {f(s['false_alarm_rate'])} | {f(s['median_lead_certain'])} | "
                     f"{f(s['elapsed_median_lead_certain'])} | {s['warnable']} / {s['labelled']} | "
                     f"{f(s['recall_before_certain_warnable'])} | {'yes' if not missed else 'no: ' + ', '.join(missed)} |")
    lines += ["", f"Held-out episodes in all: {sum(s['held_out'] for s in summaries)}.", ""]
    return lines


def write_report(results: Path, dest: Path, train_fraction: float = 0.5, target: float = 0.1, command: str = "",
                 machine: str = "") -> list[Path]:
    """Per task: the combination fitted on the first `train_fraction` of its seeds (saved as
    `failure_monitor_<task>.json`, loadable by `Combination.load`), its scores on the rest, a table
    and a plot of AUROC against the step (`README.md`, `failure_auroc.png`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_episodes(results)
    dest.mkdir(parents=True, exist_ok=True)
    tasks = sorted({r["task"] for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.6), squeeze=False)
    lines = ["# Failure monitor: does it warn before an episode fails?", "",
             f"Command: `{command}`; machine: {machine}; episodes: {len(rows)} ({Path(results).name}).", "",
             "Per task the combination is fitted on the first half of the seeds and scored on the other half (held out); "
             f"alarm threshold at {int(100 * target)}% false alarms on the training seeds (the monitor's: one "
             "constant; 'threshold by step': a curve over the step, the ablation). Lead = failure step "
             "(after the stage reward's last rise) - alarm step.", ""]
    written, summaries = [], []
    for ax, task in zip(axes[0], tasks, strict=True):
        task_rows = [r for r in rows if r["task"] == task]
        train = set(split_seeds({r["seed"] for r in task_rows}, train_fraction)[0])
        try:
            result = evaluate(task_rows, train, target)
        except ValueError as err:
            lines += [f"## {task}", "", f"Not scored: {err}", ""]
            continue
        combo = result["combination"]
        if "progress_lag" in combo.signals:  # the monitor that loads it follows the same demonstrations
            ref = read_reference(results, task)
            combo.reference, combo.reference_stride = ref["states"], ref["stride"]
        summaries.append(task_summary(task, result))
        combo.save(dest / f"failure_monitor_{task}.json")
        written.append(dest / f"failure_monitor_{task}.json")
        lines += [f"## {task}", "", f"{result['train_episodes']} training episodes, {result['test_episodes']} held out "
                  f"({sum(not r['success'] for r in task_rows if r['seed'] not in train)} failures); checkpoints: "
                  f"{', '.join(sorted({r['label'] for r in task_rows}))}; episode limit: "
                  f"{', '.join(str(n) for n in sorted({r.get('max_steps', EPISODE_STEPS) for r in task_rows}))} steps.", "",
                  "| rule | false alarms (held out) | recall | alarm before the failure step | median lead (steps) "
                  "| alarm before failure was certain | median lead to it (steps) |",
                  "|---|---|---|---|---|---|---|"]
        for name, s in result["rules"].items():
            lines.append(f"| {name} | {s['false_alarm_rate']} | {s['recall']} | {s['recall_before_failure_step']} | "
                         f"{s['median_lead_steps']} | {s['recall_before_certain']} | {s['median_lead_certain_steps']} |")
        labelled = [r for r in task_rows if r["seed"] not in train and "certain_failure_step" in r]
        if labelled:
            gaps = [certain_step(r) - r["failure_step"] for r in labelled]
            how = {"restart": f"restart labels every {RESTART_EVERY} steps", "repair": f"repair labels every {REPAIR_EVERY} steps"}
            methods = sorted({r.get("label_method", "restart") for r in labelled})
            lines += ["", f"Failure certain ({', '.join(how[m] for m in methods)}) for {len(labelled)} held-out "
                      f"failures: {sum(g > 0 for g in gaps)} recoverable past their failure step, "
                      f"{sum(g < 0 for g in gaps)} certain before it, median {float(np.median(gaps))} steps "
                      f"after it; replays that reproduced the episode: "
                      f"{sum(r['replayed'] for r in labelled)} / {len(labelled)}."]
        curves = result["auroc_by_step"]
        steps = list(next(iter(curves.values())))
        lines += ["", "AUROC of \"this episode will fail\" among the episodes still running at step t:", "",
                  "| signal | " + " | ".join(str(t) for t in steps) + " |", "|---|" + "---|" * len(steps)]
        for name, curve in curves.items():
            lines.append(f"| {name} | " + " | ".join("-" if v is None else f"{v:.2f}" for v in curve.values()) + " |")
            ax.plot(steps, [np.nan if v is None else v for v in curve.values()], label=name,
                    linewidth=2.5 if name == "combination" else 1.2)
        ax.axhline(0.5, color="grey", linestyle=":", linewidth=1)
        ax.set_title(task)
        ax.set_xlabel("step")
        ax.set_ylim(0, 1)
        lines.append("")
    axes[0][0].set_ylabel("AUROC (held-out episodes running at t)")
    axes[0][-1].legend(fontsize="x-small")
    fig.tight_layout()
    fig.savefig(dest / "failure_auroc.png", dpi=110)
    head = 6  # after the title, the command and the rule's description
    lines[head:head] = summary_table(summaries)
    notes = sorted({r.get("note") or "not recorded" for r in rows})
    machines = sorted({r.get("machine") or "not recorded" for r in rows})
    lines += ["## What shared the machine", "", *[f"- {n}" for n in notes], "",
              "## Where the episodes were recorded", "", *[f"- {m}" for m in machines], ""]
    (dest / "README.md").write_text("\n".join(lines))
    return [dest / "README.md", dest / "failure_auroc.png", *written]
