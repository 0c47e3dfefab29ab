"""Why does the camera path learn (or not)? Short in-process training runs of camera variants on
one dataset, same seed and batches, logging per-stage time and the loss terms of J_N.

    .venv/bin/python benchmarks/diagnose_camera.py --root outputs/data/tc_cam96 --steps 150 \
        --variant paper_bn: --variant gn_online:backbone_norm=group_norm ...

A variant is `name:field=value,field=value` over `configs/viper_cpu_pixels.json`'s policy fields
(values parsed as JSON where they parse). Per logged step it writes action_l1, state_l1,
extero_mse and `extero_target_std` (the std over the batch of the layer-normalised target features:
about 1 when targets are informative, near 0 when the backbone maps every frame to the same
features, i.e. the image term has collapsed), plus a held-out action L1 on episodes the training
split never sees. Results: one JSON per run (`--out`), with the machine and what else ran.
"""

import argparse
import json
import time
from pathlib import Path

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.processor_viper import make_viper_pre_post_processors
from lerobot_policy_viper.bench.machine import machine

ROOT = Path(__file__).resolve().parents[1]
PRESET = ROOT / "configs" / "viper_cpu_pixels.json"


def parse_variant(text: str) -> tuple[str, dict]:
    name, _, body = text.partition(":")
    overrides = {}
    for item in filter(None, body.split(",")):
        key, _, value = item.partition("=")
        try:
            overrides[key] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key] = value
    return name, overrides


def make_config(meta, overrides: dict) -> ViperConfig:
    fields = {k: v for k, v in json.loads(PRESET.read_text())["policy"].items() if k not in ("type", "push_to_hub")}
    fields.update(overrides)
    features = dataset_to_policy_features(meta.features)
    outputs = {k: f for k, f in features.items() if k == ACTION}
    inputs = {k: f for k, f in features.items() if k != ACTION}
    return ViperConfig(input_features=inputs, output_features=outputs, **{**fields, "device": "cpu"})


def held_out_l1(policy, pre, batches) -> float:
    policy.eval()
    with torch.no_grad():
        values = [policy.forward(b)[1]["action_l1"] for b in batches]
    policy.train()
    return sum(values) / len(values)


def run_variant(args, name: str, overrides: dict) -> dict:
    torch.manual_seed(args.seed)
    meta = LeRobotDataset(args.repo_id, root=args.root).meta
    cfg = make_config(meta, overrides)
    delta = cfg.delta_timestamps(meta)
    episodes = list(range(meta.total_episodes))
    train_eps, val_eps = episodes[: -args.val_episodes], episodes[-args.val_episodes :]
    train = LeRobotDataset(args.repo_id, root=args.root, episodes=train_eps, delta_timestamps=delta,
                           image_transforms=None)
    val = LeRobotDataset(args.repo_id, root=args.root, episodes=val_eps, delta_timestamps=delta)
    policy = ViperPolicy(cfg)
    pre, _ = make_viper_pre_post_processors(cfg, dataset_stats=meta.stats)
    g = torch.Generator().manual_seed(args.seed)
    loader = torch.utils.data.DataLoader(train, batch_size=args.batch_size, shuffle=True, generator=g,
                                         num_workers=0, drop_last=True)
    val_loader = torch.utils.data.DataLoader(val, batch_size=args.batch_size, shuffle=True,
                                             generator=torch.Generator().manual_seed(0), num_workers=0)
    val_batches = [pre(b) for _, b in zip(range(args.val_batches), val_loader)]
    optim = torch.optim.AdamW(policy.get_optim_params(), lr=cfg.optimizer_lr, weight_decay=cfg.optimizer_weight_decay)
    log, times = [], {"data": 0.0, "forward": 0.0, "backward": 0.0, "optimizer": 0.0}
    step, it = 0, iter(loader)
    policy.train()
    while step < args.steps:
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        batch = pre(batch)
        t1 = time.perf_counter()
        loss, info = policy.forward(batch)
        t2 = time.perf_counter()
        optim.zero_grad()
        loss.backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
        optim.step()
        policy.update()
        t4 = time.perf_counter()
        for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3), strict=True):
            times[key] += dt
        step += 1
        if step % args.log_every == 0 or step == 1:
            entry = {"step": step, **{k: round(v, 4) for k, v in info.items()}}
            if step % args.val_every == 0:
                entry["val_action_l1"] = round(held_out_l1(policy, pre, val_batches), 4)
            log.append(entry)
            print(name, entry, flush=True)
    per_step = {k: round(v / step, 3) for k, v in times.items()}
    return {"variant": name, "overrides": overrides, "steps": step, "s_per_step": per_step, "log": log,
            "final_val_action_l1": held_out_l1(policy, pre, val_batches)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--root", type=Path, required=True)
    ap.add_argument("--repo-id", default="local/viper_aloha")
    ap.add_argument("--variant", action="append", required=True, help="name:field=value,...")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--val-episodes", type=int, default=5)
    ap.add_argument("--val-batches", type=int, default=4)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--val-every", type=int, default=50)
    ap.add_argument("--note", default="nothing else running", help="what else shared the machine")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    results = [run_variant(args, *parse_variant(v)) for v in args.variant]
    out = {"command": "benchmarks/diagnose_camera.py " + " ".join(f"--variant {v}" for v in args.variant)
           + f" --steps {args.steps} --batch-size {args.batch_size}",
           "dataset": {"root_name": args.root.name, "note": "50 TransferCube demos, 96x128 top camera + joints"},
           "machine": f"{machine()}, {torch.get_num_threads()} torch threads; {args.note}",
           "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
