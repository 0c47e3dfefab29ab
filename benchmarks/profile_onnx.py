"""Where an ONNX Runtime action spends its time: the exported encoder (one camera frame) and planner
(one plan) timed alone and one after the other, per thread count and spin setting, beside
PyTorch's backbone and model call on the same inputs, in one process.

    .venv/bin/python benchmarks/profile_onnx.py [--presets state camera paper] [--calls 40] [--note "..."]

`bench_inference.py` times whole `select_action` calls of every variant interleaved; this one
splits an action into its two graph calls to say where a goal is missed. Spinning: ONNX Runtime's
intra-op threads spin after a run (`session.intra_op.allow_spinning`, on by default); with two
sessions on two cores, one session's spinning threads take the cores the other needs (the
runtime turns it off). Random weights (`bench.workloads`), batch 1. Results: one JSON (`--out`).
"""

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from lerobot_policy_viper.bench.machine import machine
from lerobot_policy_viper.bench.workloads import PRESETS, make
from lerobot_policy_viper.export.onnx_export import example_inputs, export_onnx
from lerobot_policy_viper.export.onnx_runtime import ENCODER_FILE, PLANNER_FILE, import_onnxruntime

ROOT = Path(__file__).resolve().parents[1]


def median_ms(fn, calls: int) -> float:
    times = []
    for _ in range(calls + 3):  # 3 warm-up calls
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return round(1000 * statistics.median(times[3:]), 2)


def profile(preset: str, calls: int, folder: Path) -> dict:
    ort = import_onnxruntime()
    image, _, viper_kw, _ = PRESETS[preset]
    torch.manual_seed(0)
    policy = make("viper", image, viper_kw).eval()
    policy.save_pretrained(folder / "ckpt")
    export_onnx(folder / "ckpt", folder / "onnx")
    frames, (states, extero) = example_inputs(policy, 1)
    row = {"preset": preset, "image": image, "threads_torch": torch.get_num_threads()}
    with torch.no_grad():
        if frames:
            row["torch_backbone_ms"] = median_ms(lambda: policy.model.frame_features(frames[0]), calls)
        row["torch_planner_ms"] = median_ms(lambda: policy.model(states, extero), calls)
    feeds_plan = {"state_history": states.numpy(), "extero_history": extero.numpy()}
    for spin in ("1", "0"):
        for threads in (1, 2):
            options = ort.SessionOptions()
            options.intra_op_num_threads = threads
            options.add_session_config_entry("session.intra_op.allow_spinning", spin)

            def session(name, options=options):
                return ort.InferenceSession(str(folder / "onnx" / name), options, providers=["CPUExecutionProvider"])

            planner = session(PLANNER_FILE)
            key = f"spin{spin}_threads{threads}"
            row[f"{key}_planner_ms"] = median_ms(lambda p=planner: p.run(None, feeds_plan), calls)
            if frames:
                encoder = session(ENCODER_FILE)
                feeds_enc = {encoder.get_inputs()[0].name: frames[0].numpy()}
                row[f"{key}_encoder_ms"] = median_ms(lambda e=encoder, f=feeds_enc: e.run(None, f), calls)
                row[f"{key}_both_ms"] = median_ms(
                    lambda e=encoder, p=planner, f=feeds_enc: (e.run(None, f), p.run(None, feeds_plan)), calls)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["state", "camera", "paper"], choices=list(PRESETS))
    ap.add_argument("--calls", type=int, default=40, help="timed calls per measurement (paper: a quarter)")
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine (recorded)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "onnx_profile" / "profile.json")
    args = ap.parse_args()
    rows = []
    for preset in args.presets:
        with tempfile.TemporaryDirectory() as tmp:
            rows.append(profile(preset, max(3, args.calls // 4) if preset == "paper" else args.calls, Path(tmp)))
        print(json.dumps(rows[-1]), flush=True)
    result = {"command": " ".join(["benchmarks/profile_onnx.py", *sys.argv[1:]]), "machine": machine(),
              "torch": torch.__version__, "onnxruntime": import_onnxruntime().__version__, "note": args.note,
              "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
