"""Train Viper from Python on a LeRobotDataset (what lerobot-train does, in 40 lines).

    .venv/bin/python examples/train_from_python.py --root data/stack_cube --steps 200 --out outputs/py_train
"""

import argparse
from pathlib import Path

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_policy_viper.bench.sizes import viper_config
from lerobot_policy_viper.configuration_viper import ViperConfig
from lerobot_policy_viper.modeling_viper import ViperPolicy
from lerobot_policy_viper.processor_viper import make_viper_pre_post_processors

REPO_ID = "local/viper_aloha"


def make_config(meta) -> ViperConfig:
    features = dataset_to_policy_features(meta.features)
    outputs = {k: f for k, f in features.items() if k == ACTION}
    inputs = {k: f for k, f in features.items() if k != ACTION}
    return viper_config(inputs, outputs, device="cpu", optimizer_lr=1e-4)  # the CPU size (bench.sizes)


def make_dataset(cfg: ViperConfig, root: Path, meta) -> LeRobotDataset:
    # The policy's own data windows: dense proprio, only the camera frames it uses, N actions.
    return LeRobotDataset(REPO_ID, root=root, delta_timestamps=cfg.delta_timestamps(meta))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--out", type=Path, default=Path("outputs/py_train"))
    args = ap.parse_args()

    meta = LeRobotDataset(REPO_ID, root=args.root).meta
    cfg = make_config(meta)
    policy = ViperPolicy(cfg)
    pre, post = make_viper_pre_post_processors(cfg, dataset_stats=meta.stats)
    loader = torch.utils.data.DataLoader(make_dataset(cfg, args.root, meta), batch_size=16, shuffle=True,
                                         num_workers=2, drop_last=True)
    optim = torch.optim.AdamW(policy.get_optim_params(), lr=cfg.optimizer_lr, weight_decay=cfg.optimizer_weight_decay)

    step = 0
    policy.train()
    while step < args.steps:
        for batch in loader:
            loss, info = policy.forward(pre(batch))
            optim.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
            optim.step()
            policy.update()  # the EMA target encoder, if configured (lerobot-train calls it too)
            if step % 20 == 0:
                print(step, {k: round(v, 4) for k, v in info.items()})
            step += 1
            if step == args.steps:
                break
    policy.save_pretrained(args.out)
    pre.save_pretrained(args.out)
    post.save_pretrained(args.out)
    print(f"saved to {args.out}")


if __name__ == "__main__":
    main()
