#!/usr/bin/env bash
# The main job, for now: a synthetic LeRobotDataset (no simulator yet) and a few real
# `lerobot-train --policy.type=viper` steps on it, offline, on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-outputs/demo}
PY=.venv/bin/python
export HF_HUB_OFFLINE=1
if [ ! -f "$OUT/data/meta/info.json" ]; then
  rm -rf "$OUT/data"
  $PY -c "from lerobot_policy_viper.synthetic import make_synthetic_dataset as m; m('$OUT/data', repo_id='local/synthetic', n_episodes=4, length=120)"
fi
rm -rf "$OUT/train"
.venv/bin/lerobot-train --dataset.repo_id=local/synthetic --dataset.root="$OUT/data" \
  --policy.type=viper --policy.push_to_hub=false --policy.device=cpu \
  --policy.dim_model=128 --policy.n_heads=4 --policy.dim_feedforward=512 --policy.n_layers=2 \
  --steps=20 --batch_size=4 --num_workers=0 --save_freq=20 --log_freq=5 \
  --output_dir="$OUT/train" --wandb.enable=false
echo "checkpoint: $OUT/train/checkpoints/last/pretrained_model"
