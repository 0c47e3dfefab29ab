"""Parameter counts, train step time and inference ms per action: Viper vs LeRobot's ACT.

Both policies see the same image size and batch in the same run, on the same device (timings on
a shared machine are noisy: compare the ratios). Usage:

    .venv/bin/python benchmarks/bench_policy.py [--presets paper paper-pool2 camera] [--device cuda]
        [--batch 16] [--out benchmarks/results/policy/policy.json]

`paper-pool2` is the paper preset with `--policy.image_token_pool=2` (`configs/viper_paper_pool2.json`;
ACT unchanged). On CUDA every timer waits for the card (`torch.cuda.synchronize`); the GPU row of
docs/performance.md is `--device cuda --presets paper paper-pool2 --batch 16` (the preset's batch), a few
minutes on one card.
"""

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from lerobot_policy_viper.bench import workloads
from lerobot_policy_viper.bench.machine import machine
from lerobot_policy_viper.bench.workloads import train_batch

# name -> (image (h, w), batch, Viper overrides, ACT overrides): workloads' presets, and the paper preset
# with pooled image tokens (80 per frame, not 300; `configs/viper_paper_pool2.json`, ACT unchanged)
PRESETS = {
    "paper": workloads.PRESETS["paper"],  # Viper's paper settings; ACT's LeRobot defaults
    "paper-pool2": (*workloads.PRESETS["paper"][:2], {"image_token_pool": 2}, workloads.PRESETS["paper"][3]),
    "camera": workloads.PRESETS["camera"],  # the CPU sizes viper-bench trains (bench.sizes), 96x128
}


def sync(device):
    """Wait for queued kernels, so that a timer measures the work and not its launch."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize(device)


def time_train_step(policy, batch, repeats, device="cpu"):
    policy.train()
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)
    times = []
    for i in range(repeats + 1):
        sync(device)
        start = time.perf_counter()
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sync(device)
        if i:  # first step is warm-up
            times.append(time.perf_counter() - start)
    return statistics.median(times)


@torch.no_grad()
def time_inference(policy, image, steps, device="cpu"):
    """Median and mean ms per select_action call over `steps` env steps (one env, current frame
    only, already on the device), the action back on the host as an env needs it."""
    policy.eval()
    policy.reset()
    g = torch.Generator().manual_seed(1)
    times = []
    for i in range(steps + 1):
        obs = {k: v.to(device) for k, v in workloads.observation(image, g).items()}
        sync(device)
        start = time.perf_counter()
        policy.select_action(obs).cpu()
        if i:
            times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times), 1000 * statistics.mean(times)


@torch.no_grad()
def time_inference_without_cache(policy, image, steps, device="cpu"):
    """Median ms per action when every re-plan runs the backbone on all F history frames (the
    authors' release does this); the plugin's cache runs it on the new frame only."""
    policy.eval()
    cfg, g = policy.config, torch.Generator().manual_seed(1)
    times = []
    for i in range(steps + 1):
        states = torch.randn(1, cfg.proprio_history, 14, generator=g).to(device)
        frames = torch.rand(1, cfg.image_history_frames, 3, *image, generator=g).to(device)
        sync(device)
        start = time.perf_counter()
        policy.model(states, policy.model.camera_features([frames]))
        sync(device)
        if i:
            times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


def bench(name, kind, policy, batch_size, image, train_repeats, infer_steps, device="cpu"):
    params = sum(p.numel() for p in policy.parameters())
    step_s = time_train_step(policy, train_batch(policy, batch_size, image, device), train_repeats, device)
    row = {"preset": name, "policy": kind, "image": list(image), "batch": batch_size, "device": device,
           "params_M": round(params / 1e6, 2), "train_step_s": round(step_s, 3)}
    if kind == "viper":
        med, mean = time_inference(policy, image, infer_steps, device)
        no_cache = time_inference_without_cache(policy, image, max(1, infer_steps // 2), device)
        row.update(ms_per_action=round(med, 1), mu=policy.config.n_action_steps,
                   ms_per_action_no_feature_cache=round(no_cache, 1))
    else:
        chunk_cfg = policy.config
        n = chunk_cfg.n_action_steps
        chunk_cfg.n_action_steps = 1  # one query per step: the ms a mu=1 / ensembled ACT pays per action
        policy.reset()
        med, _ = time_inference(policy, image, infer_steps, device)
        chunk_cfg.n_action_steps = n
        policy.reset()
        _, amortised = time_inference(policy, image, max(infer_steps, n), device)
        row.update(ms_per_query=round(med, 1), ms_per_action_chunked=round(amortised, 2), n_action_steps=n)
    print(json.dumps(row), flush=True)
    return row


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    ap.add_argument("--train-repeats", type=int, default=3)
    ap.add_argument("--infer-steps", type=int, default=20)
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N: both policies run there")
    ap.add_argument("--batch", type=int, default=None, help="train batch for every preset (default: the preset's)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/policy/policy.json"))
    args = ap.parse_args()
    if args.batch is not None and args.batch < 1:
        ap.error(f"--batch must be a positive integer, got {args.batch}")
    on_cuda = torch.device(args.device).type == "cuda"
    if on_cuda and not torch.cuda.is_available():
        ap.error(f"--device {args.device}: no CUDA device here (torch.cuda.is_available() is False)")
    rows = []
    for name in args.presets:
        image, batch_size, viper_kw, act_kw = PRESETS[name]
        batch_size = batch_size if args.batch is None else args.batch
        for kind, kw in (("viper", viper_kw), ("act", act_kw)):
            torch.manual_seed(0)
            policy = workloads.make(kind, image, kw, device=args.device)
            rows.append(bench(name, kind, policy, batch_size, image, args.train_repeats, args.infer_steps, args.device))
    card = torch.cuda.get_device_name(args.device) if on_cuda else None
    result = {"machine": f"{machine()}, {torch.get_num_threads()} torch threads",
              "torch": torch.__version__, "cuda": torch.cuda.is_available(), "device": args.device, "card": card,
              "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
