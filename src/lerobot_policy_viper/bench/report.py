"""`viper-bench report`: tables and plots from the results file alone (and, where they exist, the
timing files `timing.json` / `timing_<track>.json` and `checkpoints.jsonl` beside it).

Table I layout: one row per policy and inference mode, per task the success % at the track's
budget with its Wilson 95% interval, then ms per action, parameters, train s/step and samples/s.
Table II layout: Viper's ablations. Per task and track, how far the episodes got (the share that
reached each reward stage) and a success-versus-training-time PNG.
"""

import json
import math
import os
import re
from collections import defaultdict
from pathlib import Path

from ..tasks.tasks import TASKS, get_task
from ..configuration_viper import ViperConfig
from .grid import (ABLATIONS, ATTRIBUTION, BASELINES, CAMERA_ABLATIONS, COMMON, CONFIGS, PAPER_MODE, POLICIES,
                   REPLANNING, TRACKS)
from .runner import is_current, read_jsonl
from .stats import overlap


def final_eval(row: dict, mode: str) -> dict | None:
    """The evaluation at the largest mark (the cell's budget) in `mode`."""
    evals = [e for e in row["evals"] if e["mode"] == mode]
    return max(evals, key=lambda e: e["mark_min"]) if evals else None


def _cell_text(e: dict | None) -> str:
    if e is None:
        return "-"
    lo, hi = e["wilson95_pct"]
    return f"{e['success_pct']:.0f}% [{lo:.0f}, {hi:.0f}]"


def table(rows: list[dict], track: str, policies: tuple[str, ...], timing: dict) -> str:
    """Markdown table in the paper's Table I layout for one track (seed 0, the policies' own lr)."""
    chosen = [r for r in rows if r["track"] == track and r["policy"] in policies and r["lr"] is None]
    tasks = [t for t in TASKS if any(r["task"] == t for r in chosen)]
    if not tasks:
        return ""
    head = "| policy (mode) | " + " | ".join(tasks) + " | ms/action | params | train s/step | samples/s |"
    lines = [head, "|" + "---|" * (len(tasks) + 5)]
    for policy in policies:
        modes = sorted({e["mode"] for r in chosen if r["policy"] == policy for e in r["evals"]})
        for mode in modes:
            cells = []
            for task in tasks:
                matches = [r for r in chosen if r["policy"] == policy and r["task"] == task]
                cells.append(", ".join(_cell_text(final_eval(r, mode)) for r in matches) or "-")
            same = [r for r in chosen if r["policy"] == policy]
            t = timing.get(f"{policy}/{mode}/{track}", {})
            lines.append(f"| {policy} ({mode}) | " + " | ".join(cells) +
                         f" | {t.get('ms_per_action_mean', '-')} | {_params(t)} | "
                         f"{_mean([r['s_per_step'] for r in same])} | {_mean([r['samples_per_s'] for r in same])} |")
    return "\n".join(lines)


def _params(t: dict) -> str:
    return f"{t['params'] / 1e6:.2f}M" if "params" in t else "-"


def _mean(values: list[float]) -> str:
    return f"{sum(values) / len(values):.2f}" if values else "-"


def verdict(label: str, a: dict, b: dict) -> str:
    """The verdict on evaluation `a` (of `label`) against `b`: no measurable difference where their
    Wilson intervals overlap, else whether `label` is better or worse."""
    if overlap(a["wilson95_pct"], b["wilson95_pct"]):
        return "no measurable difference"
    return f"{label} better" if a["success_pct"] > b["success_pct"] else f"{label} worse"


def comparisons(rows: list[dict], track: str, against: tuple[str, ...] = BASELINES) -> list[str]:
    """Plain statements, per task at the budget: every mode of the policies `against` measured against
    the policy it is compared to (`PolicySpec.compare_to`: Viper in its first mode, or an ACT variant
    against ACT in the same mode), same training seed; each says whether the two trained on one CPU
    model (`cpu_of`), since a wall-clock budget buys different step counts on different ones."""
    out = []
    for task in TASKS:
        here = [r for r in rows if r["task"] == task and r["track"] == track and r["lr"] is None]
        for r in sorted((r for r in here if r["policy"] in against), key=lambda r: (r["seed"], against.index(r["policy"]))):
            base = POLICIES[r["policy"]].compare_to
            for mode in sorted({e["mode"] for e in r["evals"]}) if r["policy"] != base else ():
                ref = _reference(here, base, r["seed"], None if base == "viper" else mode)
                if ref is None:
                    continue
                b_row, b = ref
                o = final_eval(r, mode)
                label = "Viper" if base == "viper" else f"{base} ({mode})"
                out.append(f"- {task}, {track}: {label} {b['success_pct']:.0f}% vs {r['policy']} ({mode}) "
                           f"{o['success_pct']:.0f}%: {verdict(label, b, o)}{same_cpu_note(b_row, r)}.")
    return out


def cpu_of(row: dict) -> tuple[str | None, bool]:
    """(CPU the row trained on, whether it was inferred): its recorded `cpu`, else `cpu_likely`
    (a mark added to cells from before the CPU was recorded, with its evidence), else None."""
    if row.get("cpu"):
        return row["cpu"], False
    return row.get("cpu_likely"), bool(row.get("cpu_likely"))


PROBE_SPREAD = 1.15  # probes this far apart or more (ratio) are a different day's speed, worth saying


PROBE_WORKLOADS = ("resnet18_s", "viper_camera_step_s", "act_camera_step_s")  # `probe_steps` keys


def day_probe(row: dict) -> float | None:
    """The row's speed probe, None where the row marks it as timed beside other work (`probe_contended`:
    why), since a contended probe reads the load, not the day's speed."""
    return None if row.get("probe_contended") else row.get("probe_s")


def day_probes(a: dict, b: dict) -> tuple[float, float, str] | None:
    """The two rows' day speeds, comparable: the geometric mean of the probe workloads both recorded
    (`probe_steps`; one workload caught at a slow instant then moves the figure less), else their
    ResNet-18 probes; with a label for the first. None where either is missing or contended."""
    pa, pb = day_probe(a), day_probe(b)
    if pa is None or pb is None:
        return None
    sa, sb = a.get("probe_steps") or {}, b.get("probe_steps") or {}
    common = [k for k in PROBE_WORKLOADS if sa.get(k) and sb.get(k)]
    if len(common) < 2:
        return pa, pb, ""
    gmean = lambda steps: math.prod(steps[k] for k in common) ** (1 / len(common))  # noqa: E731
    return gmean(sa), gmean(sb), f", geometric mean of {len(common)} workloads"


def same_cpu_note(a: dict, b: dict) -> str:
    """"" when both rows trained on one recorded CPU model at about one speed; otherwise what is known
    of the two: different or unrecorded CPU models, or (same model) speed probes `PROBE_SPREAD` apart,
    since the host's speed moves from day to day and a wall-clock budget buys steps at that speed."""
    (ca, ia), (cb, ib) = cpu_of(a), cpu_of(b)
    if ca is None or cb is None:
        return " (a CPU model not recorded)"
    if ca != cb:
        return f" (different CPUs: {ca} / {cb}{', inferred' if ia or ib else ''})"
    same = "same CPU, inferred" if ia or ib else "same CPU model"
    probes = day_probes(a, b)
    if probes and max(probes[:2]) / min(probes[:2]) >= PROBE_SPREAD:
        pa, pb, how = probes
        faster = a["policy"] if pa < pb else b["policy"]
        return f" ({same}, probes {pa:.3f} / {pb:.3f} s{how}: {faster}'s day {max(pa, pb) / min(pa, pb):.2f}x faster)"
    return f" ({same})" if ia or ib else ""


def _reference(rows: list[dict], policy: str, seed: int, mode: str | None) -> tuple[dict, dict] | None:
    """(row, final evaluation) of `policy` (same seed) in `mode`, or in its first mode if None."""
    for r in rows:
        if r["policy"] == policy and r["seed"] == seed and (e := final_eval(r, mode or r["evals"][0]["mode"])):
            return r, e
    return None


def stages(rows: list[dict], track: str, policies: tuple[str, ...] = BASELINES) -> list[str]:
    """Per task, the share of episodes that reached at least each reward stage at the budget, per
    policy and mode (evaluations that recorded `stage_counts`): where the failures stop."""
    out = []
    for task in TASKS:
        names = get_task(task).STAGES
        lines = []
        for r in (r for r in rows if r["task"] == task and r["track"] == track and r["lr"] is None
                  and r["policy"] in policies):
            for mode in sorted({e["mode"] for e in r["evals"]}):
                counts = final_eval(r, mode).get("stage_counts")
                if counts:
                    reached = [sum(counts[k:]) / sum(counts) for k in range(1, len(counts))]
                    lines.append(f"| {r['policy']} ({mode}) | " + " | ".join(f"{x:.0%}" for x in reached) + " |")
        if lines:
            out += [f"{task}: episodes that reached at least each reward stage.", "",
                    "| policy (mode) | " + " | ".join(f"{k}: {n}" for k, n in enumerate(names, 1)) + " |",
                    "|---|" + "---|" * len(names), *lines, ""]
    return out


def plot_success(series: list[tuple[str, list[dict]]], title: str, path: Path) -> Path:
    """One PNG: success % (Wilson 95% bars) versus training wall-clock, one line per labelled
    series of evaluations (dicts with train_min, success_pct, wilson95_pct)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, pts in series:
        pts = sorted(pts, key=lambda e: e["train_min"])
        err = [[e["success_pct"] - e["wilson95_pct"][0] for e in pts], [e["wilson95_pct"][1] - e["success_pct"] for e in pts]]
        ax.errorbar([e["train_min"] for e in pts], [e["success_pct"] for e in pts], yerr=err, marker="o", capsize=3,
                    label=label)
    ax.set(xlabel="training wall-clock (min)", ylabel="success % (Wilson 95%)", ylim=(-2, 102), title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def curves(rows: list[dict], dest: Path) -> list[Path]:
    """Per task and track: success versus training wall-clock, every policy and mode."""
    groups = defaultdict(list)
    for r in rows:
        if r["lr"] is None:
            groups[(r["task"], r["track"])] += [(f"{r['policy']} ({mode}) s{r['seed']}",
                                                 [e for e in r["evals"] if e["mode"] == mode])
                                                for mode in sorted({e["mode"] for e in r["evals"]})]
    return [plot_success(series, f"{task}, {track} track", dest / f"curve_{task}_{track}.png")
            for (task, track), series in sorted(groups.items())]


def checkpoint_section(points: list[dict], dest: Path) -> list[str]:
    """`viper-bench checkpoints`' lines: per cell, success at every saved checkpoint (the noise of a
    figure read off one checkpoint), as a table and one PNG per cell's task and track."""
    if not points:
        return []
    by_cell = defaultdict(list)
    for p in points:
        by_cell[(p["cell"], p["mode"])].append(p)
    lines = ["## Checkpoint to checkpoint", "", "Every saved checkpoint of a cell on the same 50 seeds "
             "(`viper-bench checkpoints`): how far success moves between neighbouring checkpoints of one "
             "training run, i.e. how much a figure read off a single checkpoint can be trusted; or only chosen "
             "checkpoints (`--steps`), such as the step counts another CPU model reached by a mark.", "",
             "| cell (mode) | success at each checkpoint (minutes of training: %) | lowest - highest after the first half |",
             "|---|---|---|"]
    figures = defaultdict(list)
    for (cell, mode), pts in sorted(by_cell.items()):
        pts.sort(key=lambda p: p["train_min"])
        late = [p["success_pct"] for p in pts if p["train_min"] >= pts[-1]["train_min"] / 2]
        lines.append(f"| {cell} ({mode}) | " + ", ".join(f"{p['train_min']:.1f}: {p['success_pct']:.0f}" for p in pts)
                     + f" | {min(late):.0f} - {max(late):.0f} |")
        task, track, policy, *rest = cell.split("/")
        budget = rest[1] if len(rest) > 1 else ""  # a longer-budget cell ("/120min") gets a figure of its own
        figures[(task, track, budget)].append((f"{policy} ({mode})", pts))
    lines.append("")
    for (task, track, budget), series in sorted(figures.items()):
        name = "_".join(filter(None, ("checkpoints", task, track, budget)))
        title = f"{task}, {track} track{f', {budget} run' if budget else ''}: every checkpoint evaluated"
        path = plot_success(series, title, dest / f"{name}.png")
        lines += [f"![{path.stem}]({path.name})", ""]
    return lines


def speed_section(rows: list[dict], probes: list[dict]) -> list[str]:
    """The machine's speed as each cell's training started (its `probe_s`) beside the cell's s/step, and the
    `viper-bench probe` lines: how much of a difference in steps is the day's, not the policy's."""
    cells = [r for r in rows if r.get("probe_s") is not None]
    if not cells and not probes:
        return []
    lines = ["## Machine speed", "", "Seconds per step of fixed workloads (a ResNet-18 training step on 8 frames of "
             "96x128, and since the CPU was recorded one camera training step of the track's Viper and of its ACT at "
             "batch 8, `src/lerobot_policy_viper/bench/probe.py`), timed as each cell's training started (kept "
             "beside the run, so a cell resumed in a later start keeps it; cells that finished before that was so, "
             "from TransferCube-v0/camera/act/seed0 back, took it at their last start) and by `viper-bench probe`. "
             "A wall-clock budget buys fewer steps on a slower day: a cell's s/step over its probe is what compares "
             "across days.", ""]
    if cells:
        lines += ["| cell | CPU | probe s | train s/step | s/step over probe | Viper / ACT camera step at the probe |",
                  "|---|---|---|---|---|---|"]
        for r in cells:
            cpu, inferred = cpu_of(r)
            steps = r.get("probe_steps") or {}
            ratio = (f"{steps['viper_camera_step_s']:.2f} / {steps['act_camera_step_s']:.2f} s"
                     if "act_camera_step_s" in steps else "-")
            contended = " (contended*)" if r.get("probe_contended") else ""
            lines.append(f"| {r['cell']} | {cpu or 'not recorded'}{' (inferred)' if inferred else ''} | "
                         f"{r['probe_s']:.3f}{contended} | {r['s_per_step']:.2f} | "
                         f"{r['s_per_step'] / r['probe_s']:.1f} | {ratio} |")
        lines.append("")
        footnotes = [f"*: {r['cell']}: {r['probe_contended']}" for r in cells if r.get("probe_contended")]
        lines += [*footnotes, ""] if footnotes else []
    if probes:
        lines += ["| time (UTC) | CPU | probe s | Viper / ACT camera step s | what else shared the machine |",
                  "|---|---|---|---|---|"]
        for p in probes:
            steps = (f"{p['viper_camera_step_s']:.2f} / {p['act_camera_step_s']:.2f}" if "act_camera_step_s" in p
                     else "-")
            lines.append(f"| {p['time']} | {p.get('cpu') or 'not recorded'} | {p['probe_s']:.3f} | {steps} | {p['note']} |")
        lines.append("")
    return lines


def configurations(rows: list[dict]) -> list[str]:
    """What each policy trained with (its lerobot-train flags per track, paths relative to the
    project), its evaluated inference modes, and where and beside what the cells ran."""
    root = f"{CONFIGS.parent}/"
    lines = ["## Configurations", "", "Every cell also gets the data, output, `--steps` and `--save_freq` flags "
             "(`src/lerobot_policy_viper/bench/runner.py`); lr-search cells add their learning rate.", ""]
    for policy, track in sorted({(r["policy"], r["track"]) for r in rows}):
        spec = POLICIES.get(policy)
        if spec is None or track not in spec.flags:
            continue
        flags = " ".join((*spec.flags[track], *COMMON)).replace(root, "")
        modes = "; ".join(f"{m}: {' '.join(o) or 'as trained'}" for m, o in spec.eval_modes.items())
        lrs = sorted({r["lr_from_search"] for r in rows if (r["policy"], r["track"], r["lr"]) == (policy, track, None)
                      and r["lr_from_search"] is not None})
        searched = f" Learning rate from the search: {', '.join(f'{lr:g}' for lr in lrs)}." if lrs else ""
        lines.append(f"- **{policy}**, {track}: `{flags}`; evaluated {modes}.{searched}")
    lines += ["", "| cells | machine | commit | what else shared the machine |", "|---|---|---|---|"]
    groups = defaultdict(list)
    for r in rows:
        cpu, inferred = cpu_of(r)
        where = r.get("machine") or (f"{cpu} (inferred: {r['cpu_likely_why']})" if inferred else "not recorded")
        groups[(where, r.get("commit") or "not recorded", r["note"])].append(r["cell"])
    for (where, commit, note), cells in groups.items():
        lines.append(f"| {len(cells)}: {', '.join(cells[:3])}{', ...' if len(cells) > 3 else ''} | {where} | {commit} | {note} |")
    return lines + [""]


def timing_files(results: Path) -> list[dict]:
    """`viper-bench timing`'s files beside the results: `timing.json` (every track), then each
    `timing_<track>.json` (one track, measured on its own; its figures win for that track)."""
    files = [results.parent / "timing.json", *sorted(results.parent.glob("timing_*.json"))]
    return [json.loads(f.read_text()) for f in files if f.is_file()]


def timing_note(measured: list[dict]) -> list[str]:
    """Where the ms/action column comes from, one line per timing file."""
    if not measured:
        return ["ms/action: not measured yet (`viper-bench timing`).", ""]
    lines = []
    for m in measured:
        which = f" ({m['track']} track)" if m.get("track") else ""
        lines.append(f"ms/action{which}: `viper-bench timing`, every policy and mode{which and ' of the track'} in one "
                     f"process, mean over {m['steps']} closed-loop steps of its final checkpoint (preprocessing, "
                     f"`select_action`, postprocessing; a chunking policy pays its query once per chunk); "
                     f"{m['machine']}, commit {m['commit'] or 'not recorded'}; {m['note']}.")
    return lines + [""]


def superseded_section(rows: list[dict], timing: dict) -> list[str]:
    """The cells trained on an older version of a task's scripted demonstrations: kept as the
    "before" of the change that replaced them, out of every other table."""
    parts = ["## Cells on superseded demonstrations", "",
             "Trained on an older version of the task's scripted demonstrations "
             "(`demos.scripted.SCRIPT_VERSIONS`; version 1: the Stack Cube / Cube Storage right arm held "
             "still for 60-68 steps while it waited). The tables above hold only the current version.", ""]
    for track in ("state", "camera"):
        policies = tuple(dict.fromkeys(r["policy"] for r in rows if r["track"] == track and r["lr"] is None))
        versions = sorted({r.get("script_version", 1) for r in rows if r["track"] == track})
        if policies:
            parts += [f"### {track} track, script version {', '.join(map(str, versions))}", "",
                      table(rows, track, policies, timing), ""]
    return parts


def is_longer(row: dict) -> bool:
    """Whether a cell trained past its track's budget (the "longer budget" study, `grid("longer")`)."""
    return row["budget_min"] > TRACKS[row["track"]].budget_min


def _best(row_modes: list[tuple[dict, str]], mark: float) -> tuple[dict, str, dict] | None:
    """(row, mode, evaluation) with the highest success at `mark` among (row, mode) pairs."""
    found = [(r, m, e) for r, m in row_modes for e in r["evals"] if e["mode"] == m and e["mark_min"] == mark]
    return max(found, key=lambda f: (f[2]["success_pct"], f[2]["avg_max_reward"] or 0.0), default=None)


def longer_section(rows: list[dict], dest: Path) -> list[str]:
    """The longer budget: per task and training seed, success of every policy and mode at each mark
    (minutes of training, the checkpoint nearest it and its step in brackets), Viper's best mode against
    ACT's best at each mark, and one success-versus-time PNG per task."""
    if not rows:
        return []
    marks = sorted({e["mark_min"] for r in rows for e in r["evals"]})
    budgets = ", ".join(sorted({f"{r['budget_min']:g}" for r in rows}))
    lines = ["## Longer budget, state track", "",
             f"Cells trained for {budgets} minutes with checkpoints every "
             f"{TRACKS['state'].save_min:g} minutes; the checkpoint nearest each mark is evaluated on the same 50 "
             "held-out seeds. Viper is one trained model per task and seed, executed at mu = 1 (viper, the "
             "paper's mode), 5 (viper-mu5) and 50 (viper-chunked), and at mu = 1 with ACT's temporal ensembling "
             "(viper-ensemble); ACT chunked, at mu = 1 and with temporal "
             "ensembling. Learning rates are constant after warm-up, so a 20-minute checkpoint is what a "
             "20-minute run gives. A verdict names the two cells' speed probes where they differ by "
             f"{PROBE_SPREAD:g}x or more on one CPU model: a slower day buys fewer steps by each mark.", "",
             "| task | seed | policy (mode) | CPU | " + " | ".join(f"{m:g} min" for m in marks) + " |",
             "|---|---|---|---|" + "---|" * len(marks)]
    verdicts = []
    for task in TASKS:
        for seed in sorted({r["seed"] for r in rows if r["task"] == task}):
            here = [r for r in rows if r["task"] == task and r["seed"] == seed]
            for r in sorted(here, key=lambda r: r["policy"]):
                for mode in sorted({e["mode"] for e in r["evals"]}):
                    by_mark = {e["mark_min"]: e for e in r["evals"] if e["mode"] == mode}
                    cells = [f"{_cell_text(by_mark[m])} ({by_mark[m]['train_min']:g} min, step {by_mark[m]['step']})"
                             if m in by_mark else "-" for m in marks]
                    lines.append(f"| {task} | {seed} | {r['policy']} ({mode}) | {cpu_of(r)[0] or 'not recorded'} | "
                                 + " | ".join(cells) + " |")
            viper = [(r, m) for r in here if r["policy"].startswith("viper") for m in sorted({e["mode"] for e in r["evals"]})]
            act = [(r, m) for r in here if r["policy"] == "act" for m in sorted({e["mode"] for e in r["evals"]})]
            for mark in marks:
                v, a = _best(viper, mark), _best(act, mark)
                if v is None or a is None:
                    continue
                (vr, vm, ve), (ar, am, ae) = v, a
                verdicts.append(f"- {task}, seed {seed}, {mark:g} min: Viper's best mode ({vr['policy']}, {vm}) "
                                f"{ve['success_pct']:.0f}% vs ACT's best ({am}) {ae['success_pct']:.0f}%: "
                                f"{verdict('Viper', ve, ae)}{same_cpu_note(vr, ar)}.")
    lines += ["", *verdicts, ""] if verdicts else [""]
    for task in TASKS:
        series = [(f"{r['policy']} ({mode}) s{r['seed']}", [e for e in r["evals"] if e["mode"] == mode])
                  for r in rows if r["task"] == task for mode in sorted({e["mode"] for e in r["evals"]})]
        if series:
            path = plot_success(series, f"{task}, state track, longer budget", dest / f"longer_{task}.png")
            lines += [f"![{path.stem}]({path.name})", ""]
    return lines


def _probe_text(probe) -> str:
    if isinstance(probe, dict):
        return " / ".join(f"{probe[k]:.3f}" for k in PROBE_WORKLOADS if k in probe)
    return "-" if probe is None else f"{probe:.3f}"


def camera_curve_section(root: Path, dest: Path) -> list[str]:
    """The camera curves (`benchmarks/camera_curve.py`): per task, per run folder under `root` (one
    task and one CPU model each), every policy and training seed's success at each mark, with the
    CPU it trained on and the speed probe at its start. Rows without a task are Transfer Cube's
    (the curves before `--task`)."""
    folders = sorted(p.parent for p in root.rglob("results.jsonl"))
    by_task = defaultdict(list)
    first_task = "TransferCube-v0"  # the curves from before `camera_curve.py --task` recorded no task
    for folder in folders:
        points = read_jsonl(folder / "results.jsonl")
        by_task[points[0].get("task", first_task) if points else first_task].append((folder, points))
    lines = []
    for task in sorted(by_task, key=lambda t: list(TASKS).index(t) if t in TASKS else len(TASKS)):
        title = re.sub(r"(?<=[a-z])(?=[A-Z])", " ", task.removesuffix("-v0"))  # TransferCube-v0 -> Transfer Cube
        lines += [f"## Camera curves, {title}", "",
                  "From `benchmarks/camera_curve.py`: Viper and ACT on one camera dataset (50 scripted demos, 96x128 "
                  "top camera + joints), checkpoints evaluated on the 50 held-out seeds; success at each mark, minutes "
                  "of training in brackets. Each folder's README says how its runs ran, their schedules and what else "
                  "shared the machine; compare rows within a folder. Probe: a ResNet-18 step / one Viper / one ACT "
                  "camera training step, seconds, as the run started.", ""]
        for folder, points in by_task[task]:
            lines += _camera_curve_folder(root, folder, points, dest)
    return lines


def _camera_curve_folder(root: Path, folder: Path, points: list[dict], dest: Path) -> list[str]:
    marks = sorted({p["mark_min"] for p in points})
    runs = defaultdict(dict)
    for p in points:
        runs[(p["policy"], p.get("seed"), p.get("run") or 1)][p["mark_min"]] = p
    readme = folder / "README.md"
    name = folder.name if folder != root else f"{root.name} (first runs)"
    link = f"[{name}]({os.path.relpath(readme, dest)})" if readme.is_file() else name
    lines = [f"### {link}", "", "| policy | seed | run | CPU | probe s | " + " | ".join(f"{m:g} min" for m in marks) + " |",
             "|---|---|---|---|---|" + "---|" * len(marks)]
    for (policy, seed, run), by_mark in sorted(runs.items(), key=lambda kv: (kv[0][0], kv[0][1] or 0, kv[0][2])):
        first = next(iter(by_mark.values()))
        cells = [f"{_cell_text(by_mark[m])} ({by_mark[m]['train_min']:g})" if m in by_mark else "-" for m in marks]
        lines.append(f"| {policy} | {'-' if seed is None else seed} | {run} | {first.get('train_cpu') or 'not recorded'} | "
                     f"{_probe_text(first.get('train_probe_s'))} | " + " | ".join(cells) + " |")
    return lines + [""]


GOAL_PCT = 90  # issue 33's goal: Viper at the state preset's default mode >= 90% within GOAL_BUDGET_MIN
GOAL_BUDGET_MIN = 120  # minutes of training, on each task, and ahead of ACT's best mode at that mark
STATE_PRESET = CONFIGS / "viper_cpu_state.json"


def _execution(flags) -> tuple[int, float | None]:
    """(mu, temporal-ensembling coefficient or None) that `--policy.*` flags set (1, None unset)."""
    values = dict(f.removeprefix("--policy.").split("=", 1) for f in flags)
    coeff = values.get("temporal_ensemble_coeff", "null")
    return int(values.get("n_action_steps", 1)), None if coeff == "null" else float(coeff)


def preset_mode(preset: Path = STATE_PRESET) -> tuple[str, str]:
    """(viper-bench policy, mode) whose cells execute the preset's default mode: viper (the pinned
    paper mode) or one of the re-planning variants."""
    policy = json.loads(preset.read_text())["policy"]
    mine = (policy.get("n_action_steps", ViperConfig.n_action_steps),
            policy.get("temporal_ensemble_coeff", ViperConfig.temporal_ensemble_coeff))
    known = {_execution(PAPER_MODE): ("viper", "default")} | {
        _execution(flags): (name, mode) for name in REPLANNING for mode, flags in POLICIES[name].eval_modes.items()}
    if mine not in known:
        raise ValueError(f"{preset.name}: n_action_steps={mine[0]}, temporal_ensemble_coeff={mine[1]} is no mode "
                         f"viper-bench evaluates; known (mu, coefficient): {sorted(known, key=str)}")
    return known[mine]


def goal_section(rows: list[dict], preset: Path = STATE_PRESET) -> list[str]:
    """Per task and training seed, the goal: Viper at the preset's default mode >= GOAL_PCT% at a mark
    within GOAL_BUDGET_MIN minutes, ahead of ACT's best mode at that mark (Wilson intervals apart).
    Each task's longest state-track run of that policy counts, with the ACT cell of the same budget.
    Only with the longer-budget study's cells (nothing before they exist)."""
    if not any(is_longer(r) for r in rows):
        return []
    policy, mode = preset_mode(preset)
    state = [r for r in rows if r["track"] == "state" and r["lr"] is None and r["budget_min"] <= GOAL_BUDGET_MIN]
    lines = ["## Goal: Viper at the CPU preset's default mode", "",
             f"`configs/{preset.name}` executes the mode of viper-bench's {policy} ({mode}) cells. Goal: at least "
             f"{GOAL_PCT}% on the 50 held-out seeds at a mark within {GOAL_BUDGET_MIN} minutes of training, and "
             "ahead of ACT's best mode at that mark, on every task (each task's longest run of that policy, "
             "against the ACT cell of the same budget and seed).", ""]
    for task in TASKS:
        runs = [r for r in state if r["task"] == task and r["policy"] == policy]
        if not runs:
            lines.append(f"- {task}: open, no {policy} cell.")
        for seed in sorted({r["seed"] for r in runs}):
            budget = max(r["budget_min"] for r in runs if r["seed"] == seed)
            here = [r for r in state if r["task"] == task and r["seed"] == seed and r["budget_min"] == budget]
            viper = [(r, e) for r in here if r["policy"] == policy for e in r["evals"] if e["mode"] == mode]
            act = [(r, m) for r in here if r["policy"] == "act" for m in sorted({e["mode"] for e in r["evals"]})]
            head = f"- {task}, seed {seed} ({budget:g}-minute run)"
            reached = [(r, e) for r, e in viper if e["success_pct"] >= GOAL_PCT]
            if not reached:
                r, e = max(viper, key=lambda p: p[1]["success_pct"])
                lines.append(f"{head}: not met, {policy} ({mode}) at most {e['success_pct']:.0f}% "
                             f"({e['mark_min']:g} min).")
                continue
            vr, ve = min(reached, key=lambda p: p[1]["mark_min"])
            found = f"{policy} ({mode}) {_cell_text(ve)} at {ve['mark_min']:g} min"
            best = _best(act, ve["mark_min"])
            if best is None:
                lines.append(f"{head}: open, {found}; no ACT cell evaluated at that mark.")
                continue
            ar, am, ae = best
            v = verdict("Viper", ve, ae)
            lines.append(f"{head}: {'met' if v == 'Viper better' else 'not met'}, {found} against ACT's best ({am}) "
                         f"{_cell_text(ae)}: {v}{same_cpu_note(vr, ar)}.")
    return [*lines, ""]


def write_report(results: Path, dest: Path, camera_curves: Path | None = None) -> Path:
    """report.md and the PNGs in `dest`, from `results` and the timing files beside it (if any), with
    the camera curves' results under `camera_curves` (if given)."""
    if not results.is_file():
        raise FileNotFoundError(f"no results file {results}: run `viper-bench run` first")
    every = read_jsonl(results)
    current = [r for r in every if is_current(r)]
    rows = [r for r in current if not is_longer(r)]  # the tracks' own budgets: every table but the longer one
    superseded = [r for r in every if not is_current(r)]
    measured = timing_files(results)
    timing = {key: t for m in measured for key, t in m["ms_per_action"].items()}
    dest.mkdir(parents=True, exist_ok=True)
    parts = ["# viper-bench report", "", f"From `{results.name}` ({len(current)} cells). Success at the track's budget "
             "on 50 held-out seeds (100000+), Wilson 95% interval in brackets; a difference inside "
             "overlapping intervals is reported as no measurable effect.", "", *timing_note(measured)]
    for track in ("state", "camera"):
        t = table(rows, track, BASELINES, timing)
        if t:
            parts += [f"## Table I layout, {track} track", "", t, "", *comparisons(rows, track), ""]
            reached = stages(rows, track)
            if reached:
                parts += [f"### How far the episodes got, {track} track", "", *reached]
    if camera_curves is not None:
        parts += camera_curve_section(camera_curves, dest)
    for title, track, references, variants in (
            ("Table II layout (ablations), state track", "state", ("viper",), ABLATIONS),
            ("Attribution (each ingredient switched alone), state track", "state", ("viper", "act"), ATTRIBUTION),
            ("Camera-track variants of Viper (image-token pooling)", "camera", ("viper",), CAMERA_ABLATIONS)):
        if any(r["policy"] in variants and r["track"] == track for r in rows):
            policies = (*references, *variants)
            parts += [f"## {title}", "", table(rows, track, policies, timing), "",
                      *comparisons(rows, track, variants), "", *stages(rows, track, policies)]
    if any(r["policy"] in REPLANNING for r in rows):
        policies = ("viper", *REPLANNING)
        parts += ["## Re-planning interval, state track", "", "One trained Viper model per task, executing mu = 1 "
                  "(viper), 5 or 50 of its predicted actions per plan, or mu = 1 with ACT's temporal ensembling "
                  "(viper-ensemble).", "", table(rows, "state", policies, timing), "",
                  *comparisons(rows, "state", REPLANNING), "", *stages(rows, "state", policies)]
    parts += longer_section([r for r in current if is_longer(r)], dest)
    parts += goal_section(current)
    if superseded:
        parts += superseded_section([r for r in superseded if not is_longer(r)], timing)
    parts += speed_section(current, read_jsonl(results.parent / "probes.jsonl"))
    parts += configurations(current)
    lr_rows = [r for r in rows if r["lr"] is not None]
    if lr_rows:
        parts += ["## Learning-rate search", "", "| policy | lr | success | steps |", "|---|---|---|---|"]
        for r in sorted(lr_rows, key=lambda r: (r["policy"], r["lr"])):
            e = final_eval(r, r["evals"][0]["mode"])
            parts.append(f"| {r['policy']} | {r['lr']:g} | {_cell_text(e)} | {r['train_steps']} |")
        parts.append("")
    pngs = curves(rows, dest)
    parts += ["## Success versus training time", ""] + [f"![{p.stem}]({p.name})" for p in pngs] + [""]
    parts += checkpoint_section(read_jsonl(results.parent / "checkpoints.jsonl"), dest)
    out = dest / "report.md"
    out.write_text("\n".join(parts) + "\n")
    return out
