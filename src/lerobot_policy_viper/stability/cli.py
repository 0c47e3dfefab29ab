"""`viper-stability`: Lyapunov stability analysis of Viper checkpoints (paper §III-D, Fig. 4, Fig. 6).

    viper-stability rollout --checkpoint CKPT [--checkpoint CKPT2 ...] --task TransferCube-v0 \\
        --dataset DATA --perturb push:150:0:0.03,0,0 --perturb gripper:250:left:30 --out outputs/stability
    viper-stability layers --checkpoint CKPT --dataset DATA --index 120 --out outputs/stability/fig4.png
    viper-stability suite --checkpoint TransferCube-v0=CKPT --dataset TransferCube-v0=DATA [--checkpoint ...] \
        [--early-checkpoint TransferCube-v0=CKPT50 --policies trained early noise] --seeds 10 --mu 1 5
    viper-stability monitor --checkpoint CKPT --task TransferCube-v0 --dataset DATA --seeds 25
    viper-stability failure --checkpoint StackCube-v0:trained=CKPT [--checkpoint StackCube-v0:early=CKPT50 ...] \
        --dataset StackCube-v0=DATA --seeds 40 --kinds none push

Perturbations: push:STEP:OBJECT:DX,DY,DZ | joints:STEP:ARM:RADIANS[,..6] | gripper:STEP:ARM:DURATION.
"""

import argparse
import json
import shlex
import sys
from pathlib import Path

from ..tasks.constants import EPISODE_STEPS
from ..tasks.tasks import get_task
from .analysis import ALIGNMENTS, KINDS, SUDDEN_KINDS, Perturbation, analyse
from .lyapunov import PAIRINGS
from .layers import layer_pca_figure
from .plots import plot_stability
from .failure_eval import record as record_failures
from .failure_eval import split_seeds
from .failure_eval import write_report as failure_report
from .monitor_eval import record_episodes
from .monitor_eval import write_report as monitor_report
from .suite import POLICIES, held_out_seeds, run_suite, write_report


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="viper-stability", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("rollout", help="closed-loop V_N, l, alpha(n) under perturbations (Fig. 6)")
    r.add_argument("--checkpoint", action="append", required=True, help="a Viper pretrained_model folder (repeat)")
    r.add_argument("--task", required=True)
    r.add_argument("--dataset", required=True, help="the demonstrations (viper-record output) for the reference")
    r.add_argument("--perturb", action="append", default=[], help="kind:step:target:value (repeat)")
    r.add_argument("--seed", type=int, default=100_000)
    r.add_argument("--alpha", type=float, default=0.5, help="alpha of eq. 10, in (0, 1]")
    r.add_argument("--steps", type=int, default=EPISODE_STEPS)
    r.add_argument("--neighbours", type=int, default=5, help="demonstrations blended into the reference")
    r.add_argument("--align", choices=ALIGNMENTS, default="none",
                   help="reference time: the episode step (none, default) or the nearest phase (fits the reference "
                        "to the rollout, lowering V_N)")
    r.add_argument("--pairing", choices=PAIRINGS, default="nmpc",
                   help="stage k pairs u(k) with the measured x(n) at k=0 and predictions after (nmpc, default) or "
                        "with the predicted x(n+k+1) (shifted, as the training loss)")
    r.add_argument("--mu", type=int, default=None, help="actions executed per re-plan (default: the checkpoint's)")
    r.add_argument("--out", type=Path, default=Path("outputs/stability"))
    su = sub.add_parser("suite", help="tasks x perturbation kinds x seeds x mu, with failing controls; tables + figures")
    su.add_argument("--checkpoint", action="append", default=[], metavar="TASK=PATH", help="trained checkpoint per task")
    su.add_argument("--dataset", action="append", default=[], metavar="TASK=PATH", help="demonstrations per task")
    su.add_argument("--early-checkpoint", action="append", default=[], metavar="TASK=PATH",
                    help="control checkpoint per task (e.g. after 50 training steps), for --policies early")
    su.add_argument("--policies", nargs="+", choices=POLICIES, default=["trained", "noise"])
    su.add_argument("--kinds", nargs="+", choices=KINDS, default=list(SUDDEN_KINDS))
    su.add_argument("--seeds", type=int, default=10, help="seeds 100000.. per case")
    su.add_argument("--mu", type=int, nargs="+", default=[1, 5])
    su.add_argument("--step", type=int, default=120, help="step of the perturbation")
    su.add_argument("--steps", type=int, default=EPISODE_STEPS, help="episode length")
    su.add_argument("--results", type=Path, default=Path("outputs/stability_suite/results.jsonl"))
    su.add_argument("--dest", type=Path, default=Path("benchmarks/results/stability_suite"))
    su.add_argument("--nominal-cache", type=Path, default=Path("outputs/stability_suite/nominal"),
                    help="folder keeping the unperturbed episodes for a resumed run (delete after changing the analysis)")
    su.add_argument("--report-only", action="store_true", help="write the tables and figures from --results")
    su.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    mo = sub.add_parser("monitor", help="the runtime monitor as a failure predictor: precision, recall, ROC")
    mo.add_argument("--checkpoint", required=True)
    mo.add_argument("--task", required=True)
    mo.add_argument("--dataset", required=True)
    mo.add_argument("--kinds", nargs="+", choices=("none", *KINDS), default=["none", *SUDDEN_KINDS])
    mo.add_argument("--seeds", type=int, default=25, help="seeds 100000.. per kind")
    mo.add_argument("--step", type=int, default=120, help="step of the perturbation")
    mo.add_argument("--steps", type=int, default=EPISODE_STEPS, help="episode length")
    mo.add_argument("--results", type=Path, default=Path("outputs/stability_monitor/episodes.jsonl"))
    mo.add_argument("--dest", type=Path, default=Path("benchmarks/results/stability_monitor"))
    mo.add_argument("--report-only", action="store_true")
    mo.add_argument("--note", default="nothing else running")
    fa = sub.add_parser("failure", help="the failure monitor: fitted on training seeds, AUROC and lead on held-out ones")
    fa.add_argument("--checkpoint", action="append", default=[], help="TASK:LABEL=PATH (repeat: tasks and checkpoints)")
    fa.add_argument("--dataset", action="append", default=[], help="TASK=PATH (the recording of that task's data)")
    fa.add_argument("--kinds", nargs="+", choices=("none", *KINDS), default=["none", "push"])
    fa.add_argument("--seeds", type=int, default=40, help="seeds 100000.. per checkpoint and kind (half fit, half score)")
    fa.add_argument("--step", type=int, default=120, help="step of the perturbation (a drift's onset)")
    fa.add_argument("--steps", type=int, default=EPISODE_STEPS, help="episode length")
    fa.add_argument("--false-alarms", type=float, default=0.1, help="target false-alarm rate on the training seeds")
    fa.add_argument("--results", type=Path, default=Path("outputs/failure_monitor/episodes.jsonl"))
    fa.add_argument("--dest", type=Path, default=Path("benchmarks/results/failure_monitor"))
    fa.add_argument("--report-only", action="store_true")
    fa.add_argument("--note", default="nothing else running")
    lay = sub.add_parser("layers", help="PCA of every layer's predicted proprio trajectory (Fig. 4)")
    lay.add_argument("--checkpoint", required=True)
    lay.add_argument("--dataset", required=True)
    lay.add_argument("--index", type=int, default=120, help="dataset frame whose window is used")
    lay.add_argument("--out", type=Path, default=Path("outputs/stability/layers_pca.png"))
    return p


def _per_task(pairs: list[str], flag: str) -> dict[str, str]:
    out = {}
    for pair in pairs:
        task, sep, path = pair.partition("=")
        if not sep or not path:
            raise ValueError(f"{flag} takes TASK=PATH, got {pair!r}.")
        get_task(task)  # unknown task names list the valid ones
        out[task] = path
    return out


def _provenance() -> tuple[str, str]:
    """(this command line, this machine) for the reports."""
    from ..bench.machine import machine

    return "viper-stability " + shlex.join(sys.argv[1:]), machine()


def suite(args) -> int:
    if not args.report_only:
        checkpoints = _per_task(args.checkpoint, "--checkpoint")
        if not checkpoints:
            raise ValueError("--checkpoint TASK=PATH is required (repeat per task).")
        run_suite(checkpoints, _per_task(args.dataset, "--dataset"), args.results, args.kinds,
                  held_out_seeds(args.seeds), args.mu, args.policies,
                  early=_per_task(args.early_checkpoint, "--early-checkpoint"), step=args.step, max_steps=args.steps,
                  note=args.note, log=lambda line: print(line, flush=True), nominal_dir=args.nominal_cache)
    for path in write_report(args.results, args.dest, *_provenance()):
        print(f"wrote {path}")
    return 0


def monitor(args) -> int:
    get_task(args.task)
    if not args.report_only:
        record_episodes(args.checkpoint, args.task, args.dataset, held_out_seeds(args.seeds),
                        args.kinds, args.step, args.results, max_steps=args.steps, note=args.note,
                        log=lambda line: print(line, flush=True))
    for path in monitor_report(args.results, args.dest, *_provenance()):
        print(f"wrote {path}")
    return 0


def failure(args) -> int:
    if not args.report_only:
        datasets = _per_task(args.dataset, "--dataset")
        for spec in args.checkpoint:
            where, sep, path = spec.partition("=")
            task, colon, label = where.partition(":")
            if not sep or not colon or not path:
                raise ValueError(f"--checkpoint takes TASK:LABEL=PATH, got {spec!r}.")
            get_task(task)
            if task not in datasets:
                raise ValueError(f"--checkpoint {spec}: no --dataset {task}=PATH.")
            seeds = held_out_seeds(args.seeds)
            # failures of the seeds the report scores get restart labels
            record_failures(path, task, datasets[task], seeds, args.kinds, args.step,
                            args.results, label, max_steps=args.steps, note=args.note,
                            log=lambda line: print(line, flush=True), label_seeds=set(split_seeds(seeds)[1]))
    command, machine = _provenance()
    for path in failure_report(args.results, args.dest, target=args.false_alarms, command=command, machine=machine):
        print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.command == "layers":
            print(f"wrote {layer_pca_figure(args.checkpoint, args.dataset, args.index, args.out)}")
            return 0
        if args.command == "suite":
            return suite(args)
        if args.command == "monitor":
            return monitor(args)
        if args.command == "failure":
            return failure(args)
        perturbations = [Perturbation.parse(t) for t in args.perturb]
        reports = []
        for ckpt in args.checkpoint:
            rep = analyse(ckpt, args.task, args.dataset, perturbations, seed=args.seed, alpha=args.alpha,
                          max_steps=args.steps, neighbours=args.neighbours, alignment=args.align,
                          pairing=args.pairing, mu=args.mu).to_dict()
            reports.append(rep)
            s = rep["summary"]
            print(f"{ckpt} (mu={s['mu']}, align={s['alignment']}, pairing={s['pairing']}): success={s['success']} eq.10 holds on {100 * (s['fraction_eq10'] or 0):.0f}% of "
                  f"re-plans, alpha min {s['alpha_min']}, median {s['alpha_percentiles'].get(50)}")
            for p in s["perturbations"]:
                if p["at"] is None:
                    print(f"  {p['kind']}@{p['step']}: not applied, {p['note']}")
                    continue
                region = ("never left the bounded region" if not p["left_region"] else
                          "not back in the bounded region" if p["reentry_steps"] is None else
                          f"back in the bounded region after {p['reentry_steps']} re-plans")
                print(f"  {p['kind']}@{p['step']}: V_N {p['v_before']:.3f} -> peak {p['v_peak']:.3f} -> "
                      f"{p['v_min_after']:.3f}, {region}")
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "report.json").write_text(json.dumps(reports if len(reports) > 1 else reports[0], indent=2))
        plot_stability(reports, args.out / "stability.png")
        print(f"wrote {args.out / 'report.json'} and {args.out / 'stability.png'}")
    except (ValueError, FileNotFoundError) as e:
        print(f"viper-stability: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
