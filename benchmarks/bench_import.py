"""What importing the plugin costs a `lerobot-*` command: `import lerobot_policy_viper` in fresh
interpreters, after the LeRobot and torch modules every such command imports anyway, for this
tree and (optionally) a git revision side by side.

    .venv/bin/python benchmarks/bench_import.py [--rev HEAD~3] [--repeats 7] [--note "nothing else running"]

Every `lerobot-*` command imports the plugin through LeRobot's plugin discovery. Per tree: the
median of `--repeats` fresh interpreters of the seconds `import lerobot_policy_viper` takes once
`torch`, `torchvision` and `lerobot.policies.pretrained` are imported, and whether MuJoCo was
loaded by it. `--rev` checks that revision out into a temporary git worktree and imports its
`src/` instead (PYTHONPATH comes before the editable install). One line per run is appended to
`benchmarks/results/import/results.jsonl`.
"""

import argparse
import datetime
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from lerobot_policy_viper.bench.machine import cpu_key, machine, machine_info
from lerobot_policy_viper.bench.runner import append_jsonl, commit

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "benchmarks" / "results" / "import" / "results.jsonl"
PROBE = """
import json, sys, time
import torch, torchvision, lerobot.policies.pretrained  # what every lerobot-* command imports anyway
start = time.perf_counter()
import lerobot_policy_viper
took = time.perf_counter() - start
print(json.dumps({"s": took, "mujoco": "mujoco" in sys.modules, "file": lerobot_policy_viper.__file__}))
"""


def import_once(src: Path | None) -> dict:
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    if src is not None:
        env["PYTHONPATH"] = f"{src}{os.pathsep}{env.get('PYTHONPATH', '')}"
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(src: Path | None, repeats: int) -> dict:
    runs = [import_once(src) for _ in range(repeats)]
    expected = (src or ROOT / "src").resolve()
    if not all(Path(r["file"]).resolve().is_relative_to(expected) for r in runs):
        sys.exit(f"imported {runs[0]['file']}, not the tree under {expected}")
    return {"import_s_median": round(statistics.median(r["s"] for r in runs), 4),
            "import_s_all": [round(r["s"], 4) for r in runs], "loads_mujoco": runs[0]["mujoco"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rev", help="also measure this git revision (e.g. the commit before a change)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    line = {"time": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"), "machine": machine(),
            "cpu": cpu_key(machine_info()), "commit": commit(), "note": args.note,
            "command": "benchmarks/bench_import.py " + " ".join(sys.argv[1:]),
            "this_tree": measure(None, args.repeats)}
    if args.rev:
        with tempfile.TemporaryDirectory() as tmp:
            tree = Path(tmp) / "tree"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), args.rev],
                           check=True, capture_output=True)
            try:
                line[f"rev {args.rev}"] = measure(tree / "src", args.repeats)
            finally:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    append_jsonl(args.out, line)
    print(json.dumps(line, indent=1))


if __name__ == "__main__":
    main()
