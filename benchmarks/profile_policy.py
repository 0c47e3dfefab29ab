"""Where a train step and an inference step spend their time, per stage: Viper against LeRobot's
ACT on the same image size, batch and machine, in one run.

Train-step stages (the data loader's share is `benchmarks/bench_dataloader.py`'s and
`benchmarks/bench_demo_train.py`'s question, not this one's): backbone forward on the history frames, backbone forward on the target frames (Viper's
no-grad eq. 5 references), transformer forward (Viper's self-attention stack; ACT's encoder,
decoder and VAE encoder), the rest of the forward (tokenisers, heads, loss), backward, optimizer
step. Inference stages (one `select_action` per control step at mu = 1, ACT one query per step):
backbone, transformer, rest, their sum "action", and "action_unhooked", the same calls timed
again without the stage hooks, what lerobot-eval pays (hooks add their own overhead, and PyTorch
runs `nn.TransformerEncoderLayer` on its fused path, which "mha_fastpath" leaves on, only when no
hook is attached). Each variant (`--variants`) is measured for both policies:
"fp32" as shipped (`backbone_channels_last`: Viper trains its backbone on channels-last frames
and holds its weights channels-last in eval mode; ACT NCHW), "nchw" (Viper only:
`backbone_channels_last=False`, the code before that option, and the layout of every Viper row
in results measured before it), "channels_last" (the backbone's weights in NHWC in training too,
so its convolutions run NHWC in both policies), "bf16" (autocast, what
`--policy.use_amp=true` gives in lerobot-train and lerobot-eval), "compile" (`torch.compile` of
the whole model, in place; stages are not split there, hooks would break its graphs),
"frozen_stem" (Viper only: the pretrained configuration's backbone, conv1 + layer1 frozen and
FrozenBatchNorm2d, random weights since nothing is downloaded; ACT always uses FrozenBatchNorm2d),
"token_pool2" (Viper only: `image_token_pool=2`, 2x2 layer4 cells averaged into one image token),
"mha_fastpath" (Viper only: PyTorch's fused inference path of `nn.TransformerEncoderLayer` left on,
as before `sdpa_attention`; it shows in "action_unhooked" only, hooks switch it off),
"torch_dropout" (Viper only: PyTorch's own `nn.TransformerEncoderLayer`, whose training-time
dropout draws Bernoulli masks and sends the attention down its unfused path: the layer before
`transformer.py`'s CPU masks; eval mode is the same in both).
Variants combine with "+" ("compile+token_pool2"); ACT runs a combination without its Viper-only
parts (or not at all where nothing is left). Usage:

    .venv/bin/python benchmarks/profile_policy.py [--presets state camera paper] [--variants fp32 bf16] \\
        [--out benchmarks/results/profile/profile.json]
"""

import argparse
import contextlib
import json
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.utils.constants import OBS_ENV_STATE, OBS_STATE
from torch.utils.flop_counter import FlopCounterMode

from lerobot_policy_viper import modeling_viper
from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.testing import TOP_CAMERA

from lerobot_policy_viper.bench.machine import machine

from lerobot_policy_viper.bench.workloads import (ENV_DIM, PRESETS, VARIANTS, make, observation, train_batch,
                                                  variant_for, variant_type)

SDPA_ATTENTION = modeling_viper.sdpa_attention


# --------------------------------------------------------------------------- stage timing
class Stages:
    """Forward hooks that add each module call's wall-clock time to a named stage."""

    def __init__(self):
        self.seconds = defaultdict(float)
        self._start = {}
        self._handles = []

    def watch(self, module, name):
        def pre(m, args):
            self._start[id(m)] = time.perf_counter()

        def post(m, args, out):
            stage = name() if callable(name) else name
            self.seconds[stage] += time.perf_counter() - self._start.pop(id(m))

        self._handles += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]

    def remove(self) -> None:
        for handle in self._handles:
            handle.remove()
        self._handles = []

    def take(self) -> dict:
        out, self.seconds = dict(self.seconds), defaultdict(float)
        return out


def watch_policy(policy, stages: Stages) -> None:
    if isinstance(policy, ViperPolicy):
        m = policy.model
        if m.config.uses_images:
            stages.watch(m.backbone, lambda: "backbone_history" if torch.is_grad_enabled() else "backbone_targets")
        for layer in m.layers:
            stages.watch(layer, "transformer")
    else:
        m = policy.model
        if m.config.image_features:
            stages.watch(m.backbone, "backbone_history")
        for part in ("encoder", "decoder", "vae_encoder"):
            if getattr(m, part, None) is not None:
                stages.watch(getattr(m, part), "transformer")


def precision(variant):
    return torch.autocast("cpu", dtype=torch.bfloat16) if "bf16" in variant.split("+") else contextlib.nullcontext()


def apply_variant(policy, variant, stages):
    """channels_last: the backbone's weights in NHWC (its convolutions then run NHWC); compile:
    torch.compile of the model in place (state-dict keys unchanged)."""
    parts = variant.split("+")
    modeling_viper.sdpa_attention = contextlib.nullcontext if "mha_fastpath" in parts else SDPA_ATTENTION
    if "channels_last" in parts:
        policy.model.backbone.to(memory_format=torch.channels_last)
    if "compile" in parts:
        policy.model.compile()
    else:
        watch_policy(policy, stages)


def train_gflops(policy, batch) -> float:
    """Floating-point operations of one forward + backward (torch's FlopCounterMode: matmuls,
    convolutions and attention), in GFLOP."""
    policy.train()
    with FlopCounterMode(display=False) as counter:
        loss, _ = policy.forward(batch)
        loss.backward()
    policy.zero_grad(set_to_none=True)
    return round(counter.get_total_flops() / 1e9, 1)


def profile_train(policy, batch, variant, repeats, stages):
    policy.train()
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)
    rows = []
    for i in range(repeats + 1):
        stages.take()
        t0 = time.perf_counter()
        with precision(variant):
            loss, _ = policy.forward(batch)
        t1 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        row = stages.take()
        row["forward_rest"] = (t1 - t0) - sum(row.values())
        row.update(backward=t2 - t1, optimizer=t3 - t2, step=t3 - t0)
        if i:  # the first step is warm-up
            rows.append(row)
    return {k: round(statistics.median(r.get(k, 0.0) for r in rows), 4) for k in rows[0]}


@torch.no_grad()
def profile_inference(policy, image, variant, steps, stages):
    """Median milliseconds per select_action, per stage, then without the stage hooks (ACT: one
    query per step)."""
    policy.eval()
    if isinstance(policy, ACTPolicy):
        policy.config.n_action_steps = 1
    rows = []
    for hooked in (True, False):
        if not hooked:
            stages.remove()
        policy.reset()
        g = torch.Generator().manual_seed(1)
        for i in range(steps + 1):
            obs = observation(image, g)
            stages.take()
            t0 = time.perf_counter()
            with precision(variant):
                policy.select_action(obs)
            total = time.perf_counter() - t0
            if hooked:
                row = {("backbone" if k.startswith("backbone") else k): v for k, v in stages.take().items()}
                row.update(rest=total - sum(row.values()), action=total)
                if i:
                    rows.append(row)
            elif i:
                rows[i - 1]["action_unhooked"] = total
    return {k: round(1000 * statistics.median(r.get(k, 0.0) for r in rows), 2) for k in rows[0]}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), type=variant_type,
                    help=f"any of {VARIANTS}, or several joined by '+'")
    ap.add_argument("--train-repeats", type=int, default=3)
    ap.add_argument("--infer-steps", type=int, default=20)
    ap.add_argument("--note", default="nothing else running")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/profile/profile.json"))
    args = ap.parse_args()
    rows = []
    for preset in args.presets:
        image, batch_size, viper_kw, act_kw = PRESETS[preset]
        for kind, kw in (("viper", viper_kw), ("act", act_kw)):
            done = set()
            for variant in (variant_for(kind, image, v) for v in args.variants):
                if variant is None or variant in done:
                    continue
                done.add(variant)
                torch.manual_seed(0)
                policy, stages = make(kind, image, kw, variant), Stages()
                apply_variant(policy, variant, stages)
                batch = train_batch(policy, batch_size, image or (1, 1))
                if image is None:
                    batch = state_track_batch(policy, batch)
                row = {"preset": preset, "policy": kind, "variant": variant, "image": image, "batch": batch_size,
                       "params_M": round(sum(p.numel() for p in policy.parameters()) / 1e6, 2),
                       "train_gflop": train_gflops(policy, batch) if variant == "fp32" else None,
                       "train_s": profile_train(policy, batch, variant, args.train_repeats, stages),
                       "inference_ms": profile_inference(policy, image, variant, args.infer_steps, stages)}
                print(json.dumps(row), flush=True)
                rows.append(row)
                write(args, rows)  # row by row: an interrupted profile keeps what it measured
    print(f"wrote {args.out}")


def write(args, rows):
    result = {"machine": f"{machine()}, {torch.get_num_threads()} torch threads",
              "torch": torch.__version__, "command": " ".join(sys.argv), "note": args.note, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))


def state_track_batch(policy, batch):
    """The state-track batch: no camera, an environment-state window instead."""
    batch = {k: v for k, v in batch.items() if not k.startswith(TOP_CAMERA)}
    g = torch.Generator().manual_seed(2)
    b = batch[OBS_STATE].shape[0]
    if isinstance(policy, ViperPolicy):
        t = len(policy.config.extero_delta_indices)  # the environment state at the exteroceptive frames
        batch[OBS_ENV_STATE] = torch.randn(b, t, ENV_DIM, generator=g)
        batch[f"{OBS_ENV_STATE}_is_pad"] = torch.zeros(b, t, dtype=torch.bool)
    else:
        batch[OBS_ENV_STATE] = torch.randn(b, ENV_DIM, generator=g)
    return batch


if __name__ == "__main__":
    main()
