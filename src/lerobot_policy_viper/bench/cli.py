"""`viper-bench`: Viper against LeRobot's ACT and Diffusion Policy, same data, inputs, budget and seeds.

    viper-bench run --grid state --out outputs/bench --dry-run      # the plan and its estimated time
    viper-bench run --grid state --out outputs/bench                # run (resumes where it stopped)
    viper-bench timing --out outputs/bench --note "..."             # ms per action, one process
    MUJOCO_GL=egl viper-bench timing --track camera --note "..."    # the same, one track's cells (renders)
    viper-bench checkpoints --grid ablations --only Insertion       # every checkpoint of finished cells
    viper-bench checkpoints --grid longer --only act --steps 1800 5700 --all-modes   # chosen steps, every mode
    viper-bench probe --note "..."                                  # how fast the machine is today
    viper-bench report --out outputs/bench --dest benchmarks/results/bench

Grids: lr-search, state, camera, ablations, attribution, replanning, camera-ablations, longer, all (see `bench/grid.py`).
"""

import argparse
import json
import sys
from pathlib import Path

from .grid import POLICIES, grid
from .machine import cpu_key, machine, machine_info
from .runner import (Training, append_jsonl, best_lrs, checkpoint_curve, commit, data_dir, finished_cells,
                     measured_eval_min, read_jsonl, run_cell)


def plan(cells, done: set[str], eval_min: dict[tuple[str, str, str], float] | None = None) -> str:
    """The cells, each done or with its estimated minutes (evaluations as long as `eval_min`, the
    finished cells' measured means, says where it has them)."""
    lines, total = [], 0.0
    for cell in cells:
        minutes = 0.0 if cell.key in done else cell.estimated_min(eval_min)
        state = "done" if cell.key in done else f"~{minutes:.0f} min"
        total += minutes
        modes = ",".join(cell.eval_modes)
        lines.append(f"  {cell.key:<60} budget {cell.budget:g} min, marks {cell.marks}, modes {modes}: {state}")
    lines.append(f"{len(cells)} cells, {len(done & {c.key for c in cells})} done; estimated {total / 60:.1f} h left "
                 "(training budgets + evaluations, each as long as the finished cells' evaluations of that policy, "
                 "track and mode took; recording adds ~1 min per state and ~5 min per camera dataset)")
    return "\n".join(lines)


def timing(out: Path, results: Path, note: str, steps: int = 200, track: str | None = None) -> Path:
    """ms per action of every (policy, mode, track)'s final checkpoint, all in this one process,
    written beside the results file with the machine, the commit and `note`: `timing.json` for
    every track, `timing_<track>.json` for one (`track`), whose figures the report takes for that
    track's tables (the ratios that a table compares are then all from one process)."""
    from .grid import TRACKS, Cell
    from .timing import ms_per_action

    if track is not None and track not in TRACKS:
        raise ValueError(f"unknown track {track!r}; known: {', '.join(TRACKS)}")
    rows = [r for r in read_jsonl(results) if r["lr"] is None and r["seed"] == 0 and track in (None, r["track"])]
    if not rows:
        raise ValueError(f"no finished cell of track {track!r} in {results}")
    cells = [Cell(r["task"], r["policy"], r["track"], r["seed"]) for r in rows]
    checkpoints = [Training(out, cell).checkpoint(r["train_steps"]) for r, cell in zip(rows, cells, strict=True)]
    missing = [f"{r['cell']}: {c}" for r, c in zip(rows, checkpoints, strict=True) if not c.is_dir()]
    if missing:  # all in one process or none: a partial run would overwrite the ratios of the last one
        raise FileNotFoundError(f"{len(missing)} final checkpoints of {results} are not under {out} (a fresh clone "
                                "keeps the results, not the models): " + "; ".join(missing[:3]))
    measured = {}
    for r, cell, ckpt in zip(rows, cells, checkpoints, strict=True):
        for mode, overrides in POLICIES[r["policy"]].eval_modes.items():
            key = f"{r['policy']}/{mode}/{r['track']}"
            if key in measured:
                continue
            kw = dict(a.removeprefix("--policy.").split("=", 1) for a in overrides)
            kw = {k: json.loads(v) for k, v in kw.items()}
            measured[key] = {**ms_per_action(ckpt, r["task"], data_dir(out, r["task"], cell.track_spec), kw, steps),
                             "task": r["task"]}
            print(key, measured[key], flush=True)
    dest = results.parent / ("timing.json" if track is None else f"timing_{track}.json")
    dest.write_text(json.dumps({"machine": machine(), "cpu": cpu_key(machine_info()), "commit": commit(), "note": note,
                                "steps": steps,
                                "track": track, "ms_per_action": measured}, indent=1) + "\n")
    return dest


def probe(results: Path, note: str) -> dict:
    """The machine's speed now (`probe.step_probe`), appended to `probes.jsonl` beside the results
    with the machine (CPU model and instruction sets)."""
    import datetime

    from .probe import step_probe

    steps = step_probe()
    line = {"time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), "probe_s": steps["resnet18_s"],
            **steps, "machine": machine(), "cpu": cpu_key(machine_info()), "commit": commit(), "note": note}
    append_jsonl(results.parent / "probes.jsonl", line)
    return line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="viper-bench", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a grid of cells (resumes)")
    r.add_argument("--grid", default="state")
    r.add_argument("--seeds", type=int, default=1, help="training seeds per cell")
    r.add_argument("--only", default=None, help="run only cells whose key contains this text")
    r.add_argument("--dry-run", action="store_true", help="print the plan and its estimated time")
    r.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    t = sub.add_parser("timing", help="ms per action of the finished cells, measured in one process")
    t.add_argument("--steps", type=int, default=200, help="closed-loop steps per policy and mode")
    t.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    t.add_argument("--track", default=None, help="only this track's cells (written to timing_<track>.json; "
                   "default: every track, timing.json)")
    c = sub.add_parser("checkpoints", help="evaluate every saved checkpoint of finished cells (the noise of a "
                       "single-checkpoint figure), appended to checkpoints.jsonl beside the results")
    c.add_argument("--grid", default="state")
    c.add_argument("--only", default=None, help="only cells whose key contains this text")
    c.add_argument("--steps", type=int, nargs="+", default=None,
                   help="only the checkpoints at these steps (for example the steps another CPU model's cell reached "
                        "by its marks)")
    c.add_argument("--all-modes", action="store_true", help="every inference mode of the policy, not only its first")
    c.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    pr = sub.add_parser("probe", help="time fixed workloads (a ResNet-18 step, a Viper and an ACT camera training "
                        "step, batch 8 at 96x128): is the machine slow today, and which CPU is it? Appended to "
                        "probes.jsonl beside the results")
    pr.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    rep = sub.add_parser("report", help="tables and plots from the results file")
    rep.add_argument("--dest", type=Path, default=Path("benchmarks/results/bench"))
    rep.add_argument("--camera-curves", type=Path, default=Path("benchmarks/results/camera_curve"),
                     help="the camera curves' results (benchmarks/camera_curve.py), shown where the folder exists")
    for p in (r, t, c, pr, rep):
        p.add_argument("--out", type=Path, default=Path("outputs/bench"), help="data, checkpoints, eval logs")
        p.add_argument("--results", type=Path, default=Path("benchmarks/results/bench/results.jsonl"),
                       help="finished cells (JSONL, one line per cell): committed, so a run resumes from a fresh "
                            "clone without re-running finished cells")
    args = ap.parse_args(argv)
    results = args.results
    try:
        if args.command == "run":
            cells = [c for c in grid(args.grid, args.seeds) if args.only is None or args.only in c.key]
            done = finished_cells(results)
            print(plan(cells, done, measured_eval_min(results)))
            if args.dry_run:
                return 0
            args.out.mkdir(parents=True, exist_ok=True)
            results.parent.mkdir(parents=True, exist_ok=True)
            for cell in cells:
                if cell.key in done:
                    continue
                lrs = best_lrs(results)  # the lr search's choices, once it has run
                base = cell.spec.trains_as or cell.policy.split("-")[0]
                row = run_cell(args.out, cell, results, args.note, None if cell.lr is not None else lrs.get(base))
                print(f"{cell.key}: " + ", ".join(f"{e['mode']}@{e['mark_min']:g}min {e['success_pct']:.0f}%"
                                                  for e in row["evals"]), flush=True)
        elif args.command == "checkpoints":
            done = finished_cells(results)
            cells = [c for c in grid(args.grid) if c.key in done and (args.only is None or args.only in c.key)]
            if not cells:
                raise ValueError(f"no finished cell of grid {args.grid!r} matches --only {args.only!r}")
            for cell in cells:
                for line in checkpoint_curve(args.out, cell, results.parent / "checkpoints.jsonl", args.note,
                                             steps=args.steps, all_modes=args.all_modes):
                    print(f"{cell.key} step {line['step']} ({line['train_min']:g} min, {line['mode']}): "
                          f"{line['success_pct']:.0f}%", flush=True)
        elif args.command == "probe":
            results.parent.mkdir(parents=True, exist_ok=True)
            line = probe(results, args.note)
            print(f"probe on {line['cpu']}: ResNet-18 step {line['resnet18_s']:g} s, Viper camera step "
                  f"{line['viper_camera_step_s']:g} s, ACT camera step {line['act_camera_step_s']:g} s (batch 8, 96x128; "
                  f"Viper/ACT {line['viper_camera_step_s'] / line['act_camera_step_s']:.2f}); cells record the same "
                  "figures as probe_steps")
        elif args.command == "timing":
            print(f"wrote {timing(args.out, results, args.note, args.steps, args.track)}")
        else:
            from .report import write_report

            curves = args.camera_curves if args.camera_curves.is_dir() else None
            print(f"wrote {write_report(results, args.dest, curves)}")
    except (ValueError, FileNotFoundError, RuntimeError) as e:
        print(f"viper-bench: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
