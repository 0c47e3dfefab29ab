"""Milliseconds per action at inference, every variant interleaved: Viper as shipped, Viper with
each of the inference-speed changes (docs/performance.md) undone, and LeRobot's ACT (one query per step), at the same
image size, in one process.

Timings on this machine drift by 10-30% within minutes, so the variants are not timed one after
the other: each round runs a block of `--steps` `select_action` calls (mu = 1, batch 1, from a
reset) of every variant in turn on the same observations, and the median over all rounds but the
first (warm-up) is reported. All Viper variants hold the same weights. Variants:

    shipped       the current code
    nchw          `backbone_channels_last=False`: NCHW backbone weights in eval mode
    mha_fastpath  PyTorch's fused `nn.TransformerEncoderLayer` inference path left on
                  (no `sdpa_attention`)
    eval_walk     `nn.Module.eval()` on every call, three per control step (no `_inference_mode`)
    before        all three undone: the code before these changes
    compile       shipped, with `torch.compile` of the model and of its backbone (compiled before
                  the warm-up round; the compile time is reported apart)
    token_pool2   shipped with `image_token_pool=2` (2x2 layer4 cells per image token; the same
                  weights: pooling has no parameters), the documented deviation
    fuse_bn       shipped, the backbone's eval-mode batch norms folded into its convolutions
                  (`torch.fx.experimental.optimization.fuse`; same outputs up to rounding)
    fx_inference  shipped, the backbone through `optimization.optimize_for_inference` (the folding,
                  and oneDNN's blocked layout with prepacked weights where its heuristic wants it)
    onnx          shipped, exported by `viper-export` and run by ONNX Runtime (`--policy.runtime=onnx`;
                  the export time is reported apart, and the largest action difference from shipped
                  over the timed calls)
    monitor       shipped, with the failure monitor attached (`stability.failure_monitor`: its signals
                  and a combination's score at every re-plan; the cost does not depend on the weights)
    act           LeRobot's ACT with `n_action_steps=1` (one query per step)

Usage:

    .venv/bin/python benchmarks/bench_inference.py [--presets state camera paper] [--rounds 6] [--steps 10] \\
        [--out benchmarks/results/inference/inference.json]
"""

import argparse
import contextlib
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from lerobot_policy_viper import modeling_viper

from lerobot_policy_viper.bench.workloads import PRESETS, make, observation
from lerobot_policy_viper.bench.machine import machine

VARIANTS = ("shipped", "nchw", "mha_fastpath", "eval_walk", "before", "compile", "token_pool2", "fuse_bn",
            "fx_inference", "onnx", "monitor", "act")
IMAGE_ONLY = ("nchw", "token_pool2", "fuse_bn", "fx_inference")
SDPA_ATTENTION = modeling_viper.sdpa_attention
# the inference changes each Viper variant undoes
UNDONE = {"shipped": set(), "nchw": {"nchw"}, "mha_fastpath": {"mha_fastpath"}, "eval_walk": {"eval_walk"},
          "before": {"nchw", "mha_fastpath", "eval_walk"}, "compile": set(), "token_pool2": set(), "fuse_bn": set(),
          "fx_inference": set(), "onnx": set(), "monitor": set()}


def build(preset: str, variant: str):
    """(policy, undone changes) of a variant, in eval mode."""
    image, _, viper_kw, act_kw = PRESETS[preset]
    torch.manual_seed(0)
    if variant == "act":
        policy = make("act", image, act_kw)
        policy.config.n_action_steps = 1
        return policy.eval(), set()
    undone = UNDONE[variant]
    model_variant = "token_pool2" if variant == "token_pool2" else "nchw" if "nchw" in undone else "fp32"
    policy = make("viper", image, viper_kw, model_variant)
    if "eval_walk" in undone:
        policy._inference_mode = policy.eval  # what observe / plan / select_action called before
    if variant == "monitor":
        from lerobot_policy_viper.stability.failure_monitor import SIGNALS, Combination, FailureMonitor

        n, a = 2 * len(SIGNALS) + 1, policy.config.action_feature.shape[0]
        combo = Combination([0.1] * n, [0.0] * n, [1.0] * n, threshold=2.0, false_alarm_target=0.1)  # never fires
        policy.monitor = FailureMonitor(policy.config, -torch.ones(a), torch.ones(a), combo)
    return policy.eval(), undone


def fx_backbone(policy, variant: str) -> float:
    """Replace the (eval-mode, weights loaded) backbone's body by its fx-optimised graph; returns
    the largest absolute difference of its feature map from the original's on one random frame."""
    from torch.fx.experimental import optimization

    body = policy.model.backbone.body
    frame = torch.rand(1, 3, *next(iter(policy.config.image_features.values())).shape[-2:])
    traced = torch.fx.symbolic_trace(body)
    if variant == "fuse_bn":  # folded weights are new tensors: back to the shipped eval layout
        fast = optimization.fuse(traced).to(memory_format=policy._backbone_layout)
    else:
        fast = optimization.optimize_for_inference(traced)
    with torch.no_grad():
        diff = (fast(frame)["feature_map"] - body(frame)["feature_map"]).abs().max().item()
    policy.model.backbone.body = fast
    return diff


def onnx_policy(policy, folder: Path):
    """The policy saved, exported by viper-export and loaded with `runtime="onnx"`; (policy, export s)."""
    from lerobot_policy_viper.export.onnx_export import export_onnx
    from lerobot_policy_viper.modeling_viper import ViperPolicy

    policy.save_pretrained(folder / "ckpt")
    start = time.perf_counter()
    export_onnx(folder / "ckpt", folder / "onnx")
    export_s = round(time.perf_counter() - start, 1)
    return ViperPolicy.from_pretrained(folder / "onnx").eval(), export_s


def observations(preset: str, n: int) -> list[dict]:
    g = torch.Generator().manual_seed(1)
    return [observation(PRESETS[preset][0], g) for _ in range(n)]


def block(policy, undone: set, obs: list[dict], actions: list | None = None) -> list[float]:
    """Seconds of each select_action call of one block, from a reset (the actions appended to `actions`)."""
    modeling_viper.sdpa_attention = contextlib.nullcontext if "mha_fastpath" in undone else SDPA_ATTENTION
    policy.reset()
    times = []
    with torch.no_grad():
        for o in obs:
            start = time.perf_counter()
            action = policy.select_action(o)
            times.append(time.perf_counter() - start)
            if actions is not None:
                actions.append(action)
    modeling_viper.sdpa_attention = SDPA_ATTENTION
    return times


def bench_preset(preset: str, variants, rounds: int, steps: int) -> dict:
    if PRESETS[preset][0] is None:  # nothing of a backbone to vary on the state track
        variants = [v for v in variants if v not in IMAGE_ONLY]
    policies = {v: build(preset, v) for v in variants}
    viper = [v for v in variants if v != "act"]
    for v in viper[1:]:  # every Viper variant holds the same weights
        policies[v][0].load_state_dict(policies[viper[0]][0].state_dict())
    fx_max_abs_diff = {v: fx_backbone(policies[v][0], v) for v in ("fuse_bn", "fx_inference") if v in policies}
    export_s, tmp = None, tempfile.TemporaryDirectory()
    if "onnx" in policies:
        onnx, export_s = onnx_policy(policies["onnx"][0], Path(tmp.name))
        policies["onnx"] = (onnx, set())
    obs = observations(preset, steps)
    compile_s = None
    if "compile" in policies:
        model, start = policies["compile"][0].model, time.perf_counter()
        model.compile()
        model.backbone.compile()
        block(*policies["compile"], obs[:2])  # the compilation itself
        compile_s = round(time.perf_counter() - start, 1)
    times = {v: [] for v in variants}
    actions = {v: [] for v in ("shipped", "onnx") if v in variants}
    for r in range(rounds + 1):
        for v in variants:
            t = block(*policies[v], obs, actions.get(v))
            if r:  # round 0 is warm-up
                times[v] += t
    tmp.cleanup()
    ms = {v: round(1000 * statistics.median(t), 2) for v, t in times.items()}
    row = {"preset": preset, "image": PRESETS[preset][0], "rounds": rounds, "steps_per_block": steps, "ms_per_action": ms,
           "compile_s": compile_s, "fx_max_abs_diff": fx_max_abs_diff, "onnx_export_s": export_s}
    if len(actions) == 2:
        row["onnx_max_action_diff"] = max((a - b).abs().max().item()
                                          for a, b in zip(actions["shipped"], actions["onnx"], strict=True))
    if "act" in ms:
        row["x_act"] = {v: round(m / ms["act"], 2) for v, m in ms.items() if v != "act"}
    if "before" in ms:
        row["x_before"] = {v: round(m / ms["before"], 2) for v, m in ms.items() if v not in ("act", "before")}
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["state", "camera", "paper"], choices=list(PRESETS))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--rounds", type=int, default=6, help="timed rounds (after one warm-up round)")
    ap.add_argument("--steps", type=int, default=10, help="select_action calls per variant per round")
    ap.add_argument("--note", default="nothing else running")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/inference/inference.json"))
    args = ap.parse_args()
    rows = []
    for preset in args.presets:
        rows.append(bench_preset(preset, args.variants, args.rounds, args.steps))
        print(json.dumps(rows[-1]), flush=True)
        result = {"machine": f"{machine()}, {torch.get_num_threads()} torch threads",
                  "torch": torch.__version__, "command": " ".join(sys.argv), "note": args.note, "rows": rows}
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
