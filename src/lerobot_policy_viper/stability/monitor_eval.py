"""Is the runtime monitor a failure predictor? Record its V_N over many episodes, perturbed and
not, then score alarm rules offline.

Per episode the monitor (`StabilityMonitor`, plan consistency: each plan against the previous
plan shifted by mu) gives V_N at every re-plan; the episode's outcome is success or failure.
An alarm rule (patience p, threshold tau, baseline) fires at the first re-plan where V_N has
grown over the last p re-plans and exceeds tau times a baseline: "start", the episode's median
V_N over its first `BASELINE` re-plans, or "recent", the median over the `BASELINE` re-plans just
before (a rule that compares V_N with its own recent past; both are causal, so a robot could run
them). Over the episodes:

- precision: of the episodes with an alarm, the fraction that failed;
- recall: of the failed episodes, the fraction with an alarm;
- false-alarm rate: of the successful episodes, the fraction with an alarm (the ROC's x axis);
- lead: steps from the first alarm to the end of a failed episode (how early the warning is).

Alarms after a success cannot happen (the episode ends there), so an alarm always precedes the
outcome it is scored against. That also favours any rule that fires late: a failed episode runs
to the step limit, a successful one stops early, so "the episode is still running at step T"
predicts failure by itself. The report scores that rule (`elapsed`, no V_N at all) beside the
monitor's: the monitor is useful only where it does better than elapsed time.
"""

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..tasks.closed_loop import run_episode
from ..tasks.constants import EPISODE_STEPS
from .analysis import dataset_env, load_viper
from .monitor import StabilityMonitor
from .suite import perturbation, shared_machine

PATIENCES = (2, 3, 5, 8)
THRESHOLDS = (1.0, 1.5, 2.0, 3.0, 5.0)
ELAPSED_STEPS = (100, 150, 200, 250, 300, 350)  # the baseline rule: alarm if the episode runs past step T
BASELINE = 20  # re-plans whose median V_N is the baseline
BASELINES = ("start", "recent")


def record_episodes(checkpoint, task: str, dataset, seeds: list[int], kinds: list[str], step: int, results: Path,
                    max_steps: int = EPISODE_STEPS, note: str = "", log=print) -> Path:
    """Run `checkpoint` with the monitor on for every (kind, seed) not yet in `results` (JSONL);
    kind "none" is an unperturbed episode."""
    done = set()
    if results.is_file():
        done = {(r["kind"], r["seed"]) for r in map(json.loads, results.read_text().splitlines())}
    policy, pre, post = load_viper(checkpoint)
    monitor = StabilityMonitor(policy.config, patience=1)
    policy.monitor = monitor
    env = dataset_env(task, policy, dataset)
    results.parent.mkdir(parents=True, exist_ok=True)
    try:
        for kind in kinds:
            for seed in seeds:
                if (kind, seed) in done:
                    continue
                p = None if kind == "none" else perturbation(kind, step)
                plan_steps = []

                def on_action(t, batch, action, _seen=[None]):  # noqa: B006  (re-plan steps: new plans only)
                    if policy.last_plan is not _seen[0]:
                        _seen[0] = policy.last_plan
                        plan_steps.append(t)

                ep = run_episode(policy, pre, post, env, seed, max_steps,
                                 perturb=(lambda t, e: p.apply(e) if p and t == p.step else False),
                                 override=(lambda t, a: p.override(t, a) if p else a), on_action=on_action)
                values = [float(v[0]) for v in monitor.values]
                row = {"task": task, "kind": kind, "seed": seed, "perturb_step": None if p is None else step,
                       "success": ep.success, "steps": ep.steps, "plan_steps": plan_steps[-len(values):] if values else [],
                       "v_n": [round(v, 5) for v in values], "checkpoint": str(checkpoint), "note": note}
                with open(results, "a") as f:
                    f.write(json.dumps(row) + "\n")
                log(f"{kind} seed {seed}: success={ep.success} steps={ep.steps} replans scored={len(values)}")
    finally:
        env.close()
    return results


def first_alarm(v: np.ndarray, patience: int, tau: float, baseline: str = "start", window: int = BASELINE) -> int | None:
    """Index of the first re-plan at which the rule (patience, tau, baseline) fires, or None.
    "start": V_N over tau x its median over the first `window` re-plans; "recent": over tau x its
    median over the `window` re-plans before (no alarm in the first `window` re-plans)."""
    if baseline not in BASELINES:
        raise ValueError(f"Unknown baseline {baseline!r}; valid: {BASELINES}.")
    if len(v) <= patience:
        return None
    start = float(np.median(v[:window]))
    rising = 0
    for i in range(1, len(v)):
        rising = rising + 1 if v[i] > v[i - 1] else 0
        if rising < patience or (baseline == "recent" and i < window):
            continue
        base = start if baseline == "start" else float(np.median(v[i - window:i]))
        if v[i] > tau * base:
            return i
    return None


@dataclass
class RuleScore:
    patience: int
    tau: float
    baseline: str
    precision: float | None
    recall: float | None
    false_alarm_rate: float | None
    median_lead_steps: float | None
    alarms: int
    failures: int
    successes: int


def score(rows: list[dict], patience: int, tau: float, baseline: str = "start") -> RuleScore:
    """The monitor's rule (patience, tau, baseline) over the episodes."""
    def alarm_step(r):
        i = first_alarm(np.asarray(r["v_n"]), patience, tau, baseline)
        return None if i is None else r["plan_steps"][i]
    return _score(rows, alarm_step, patience, tau, baseline)


def score_elapsed(rows: list[dict], steps: int) -> RuleScore:
    """The baseline without V_N: alarm at step `steps` in every episode that is still running
    (scored as a RuleScore with patience 0, tau = `steps` and baseline "elapsed")."""
    return _score(rows, lambda r: steps if r["steps"] > steps else None, 0, float(steps), "elapsed")


def _score(rows: list[dict], alarm_step, patience: int, tau: float, baseline: str) -> RuleScore:
    tp = fp = 0
    leads = []
    failures = sum(not r["success"] for r in rows)
    for r in rows:
        t = alarm_step(r)
        if t is None:
            continue
        if r["success"]:
            fp += 1
        else:
            tp += 1
            leads.append(r["steps"] - t)
    successes = len(rows) - failures
    return RuleScore(patience, tau, baseline, tp / (tp + fp) if tp + fp else None, tp / failures if failures else None,
                     fp / successes if successes else None, float(np.median(leads)) if leads else None,
                     tp + fp, failures, successes)


def write_report(results: Path, dest: Path, command: str = "", machine: str = "") -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in results.read_text().splitlines()]
    scores = [score(rows, p, t, b) for b in BASELINES for p in PATIENCES for t in THRESHOLDS]
    elapsed = [score_elapsed(rows, t) for t in ELAPSED_STEPS]
    dest.mkdir(parents=True, exist_ok=True)
    fmt = lambda x, s=".2f": "-" if x is None else format(x, s)  # noqa: E731
    kinds = sorted({r["kind"] for r in rows})
    lines = [f"# Runtime monitor as a failure predictor\n\nCommand: `{command}`\n\nMachine: {machine}\n\n",
             f"{len(rows)} episodes ({', '.join(f'{k}: {sum(r['kind'] == k for r in rows)}' for k in kinds)}), "
             f"{sum(not r['success'] for r in rows)} failures. Rule: alarm at the first re-plan where the monitor's "
             f"V_N grew over `patience` re-plans and exceeds tau x a baseline: its median over the first {BASELINE} "
             f"re-plans (start) or over the {BASELINE} re-plans before (recent).\n\n",
             "| baseline | patience | tau | alarms | precision | recall | false-alarm rate | median lead (steps) |\n"
             "|---|---|---|---|---|---|---|---|\n"]
    for s in scores:
        lines.append(f"| {s.baseline} | {s.patience} | {s.tau} | {s.alarms} | {fmt(s.precision)} | {fmt(s.recall)} "
                     f"| {fmt(s.false_alarm_rate)} | {fmt(s.median_lead_steps, '.0f')} |\n")
    lines.append("\nThe baseline without V_N (alarm if the episode is still running at step T; failed episodes "
                 "run to the step limit, successful ones stop early):\n\n"
                 "| T (steps) | alarms | precision | recall | false-alarm rate | median lead (steps) |\n"
                 "|---|---|---|---|---|---|\n")
    for s in elapsed:
        lines.append(f"| {s.tau:.0f} | {s.alarms} | {fmt(s.precision)} | {fmt(s.recall)} "
                     f"| {fmt(s.false_alarm_rate)} | {fmt(s.median_lead_steps, '.0f')} |\n")
    lines.append("\n![ROC](monitor_roc.png)\n")
    lines.append(shared_machine(rows, "episodes"))
    fig, ax = plt.subplots(figsize=(5, 4.5))
    for b, style in zip(BASELINES, ("-", "-."), strict=True):
        for p in PATIENCES:
            pts = [(s.false_alarm_rate, s.recall) for s in scores if s.baseline == b and s.patience == p
                   and s.recall is not None and s.false_alarm_rate is not None]
            if pts:
                ax.plot(*zip(*sorted(pts), strict=True), ls=style, marker="o", ms=3, label=f"{b}, patience {p}")
    pts = [(s.false_alarm_rate, s.recall) for s in elapsed if s.recall is not None and s.false_alarm_rate is not None]
    if pts:
        ax.plot(*zip(*sorted(pts), strict=True), color="black", ls="--", marker="x", label="elapsed time (no V_N)")
    ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=1, label="chance")
    ax.set_xlabel("false-alarm rate (successful episodes with an alarm)")
    ax.set_ylabel("recall (failed episodes with an alarm)")
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(dest / "monitor_roc.png", dpi=110)
    plt.close(fig)
    (dest / "README.md").write_text("".join(lines))
    (dest / "scores.json").write_text(json.dumps({"monitor": [s.__dict__ for s in scores],
                                                  "elapsed": [s.__dict__ for s in elapsed]}, indent=1))
    return [dest / "README.md", dest / "scores.json", dest / "monitor_roc.png"]
