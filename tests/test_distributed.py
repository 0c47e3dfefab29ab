"""Viper on LeRobot 0.7.1's own multi-process path: `torchrun` + `lerobot-train` (DDP), 2 CPU ranks.

The test launches the documented command form, `torchrun --nproc-per-node=2 <script> <lerobot-train
flags>`, where the script is this file: run by torchrun (`__main__` below) it calls the very entry
point of the `lerobot-train` console script, `lerobot.scripts.lerobot_train.main`, unchanged, and
only observes it. It wraps LeRobot's module-level `update_policy` (which `train()` looks up by
name) with a pass-through that notes the `index` column of every batch the rank trains on and
keeps the prepared policy, and when `main()` returns it writes that rank's final state dict. Only
rank 0 writes checkpoints in 0.7.1 (`save_checkpoint` gates its writes), so this is how rank 1's
weights are seen at all.

The run uses the tiny camera dataset, so the backbone is the camera preset's ResNet-18 with
trained BatchNorm (`backbone_norm` resolves to "batch_norm" without pretrained weights); the test
also pins what 0.7.1 does with it (docs/policy.md, "Several processes").
"""

import json
import os
import sys
from pathlib import Path

PROBE_DIR = "VIPER_DDP_PROBE_DIR"


def _probe_lerobot_train() -> None:
    """Run as a torchrun rank: `lerobot-train`'s `main()`, with per-rank observations written."""
    import torch
    import torch.distributed as dist
    from lerobot.scripts import lerobot_train
    from safetensors.torch import save_file

    out = Path(os.environ[PROBE_DIR])
    rank = int(os.environ["RANK"])
    seen: dict = {"indices": []}
    update_policy = lerobot_train.update_policy

    def observed_update_policy(train_metrics, policy, batch, *args, **kwargs):
        seen["indices"].append(batch["index"].tolist())
        if "policy" not in seen:
            seen["policy"] = policy
            module = getattr(policy, "module", policy)
            seen["initial"] = {k: v.detach().clone() for k, v in module.named_parameters()}
            seen["world_size"] = dist.get_world_size()
            seen["backend"] = str(dist.get_backend())
        return update_policy(train_metrics, policy, batch, *args, **kwargs)

    lerobot_train.update_policy = observed_update_policy
    sys.argv = [str(Path(sys.executable).parent / "lerobot-train"), *sys.argv[1:]]
    lerobot_train.main()

    policy = seen.pop("policy")
    module = getattr(policy, "module", policy)
    initial = seen.pop("initial")
    seen["moved"] = [k for k, v in module.named_parameters() if not torch.equal(v.detach(), initial[k])]
    norms = [m for m in module.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    seen.update(
        wrapper=type(policy).__name__,
        broadcast_buffers=getattr(policy, "broadcast_buffers", None),
        batch_norm_classes=sorted({type(m).__name__ for m in norms}),
        parameters=[name for name, _ in module.named_parameters()],
    )
    save_file({k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()},
              out / f"rank{rank}.safetensors")
    (out / f"rank{rank}.json").write_text(json.dumps(seen))


if __name__ == "__main__":
    _probe_lerobot_train()
    sys.exit(0)


import pytest  # noqa: E402
import torch  # noqa: E402
from helpers import BIN, SUBPROCESS_ENV, run, small_cli_flags  # noqa: E402
from safetensors.torch import load_file  # noqa: E402

STEPS, BATCH = 3, 2


@pytest.mark.slow
def test_torchrun_two_cpu_ranks_train_on_different_samples_and_end_with_identical_weights(
        tmp_path, tiny_dataset_root, monkeypatch):
    probe, out = tmp_path / "probe", tmp_path / "train"
    probe.mkdir()
    monkeypatch.setitem(SUBPROCESS_ENV, PROBE_DIR, str(probe))
    monkeypatch.setitem(SUBPROCESS_ENV, "OMP_NUM_THREADS", "1")  # 2 ranks, each one thread
    run([BIN / "torchrun", "--standalone", "--nproc-per-node=2", Path(__file__),
         "--dataset.repo_id=local/tiny", f"--dataset.root={tiny_dataset_root}",
         "--policy.type=viper", *small_cli_flags(),
         f"--steps={STEPS}", f"--batch_size={BATCH}", "--num_workers=0", "--seed=1000",
         f"--save_freq={STEPS}", "--log_freq=1", f"--output_dir={out}", "--trackio.enable=false"],
        timeout=600)
    seen = [json.loads((probe / f"rank{r}.json").read_text()) for r in (0, 1)]
    state = [load_file(probe / f"rank{r}.safetensors") for r in (0, 1)]

    # LeRobot's DDP path: 2 gloo ranks, the policy wrapped in DistributedDataParallel.
    for s in seen:
        assert s["world_size"] == 2 and s["backend"] == "gloo"
        assert s["wrapper"] == "DistributedDataParallel" and s["broadcast_buffers"] is True
        assert len(s["indices"]) == STEPS and all(len(b) == BATCH for b in s["indices"])

    # Different samples: the sampler is sharded across the ranks, no frame is drawn by both.
    drawn = [sorted(i for batch in s["indices"] for i in batch) for s in seen]
    assert not set(drawn[0]) & set(drawn[1]), drawn
    assert len(set(drawn[0]) | set(drawn[1])) == 2 * STEPS * BATCH

    # Identical weights: every trained parameter equal, bit for bit, on both ranks.
    params = seen[0]["parameters"]
    assert params == seen[1]["parameters"] and state[0].keys() == state[1].keys()
    different = [k for k in params if not torch.equal(state[0][k], state[1][k])]
    assert not different, different
    # ...and they were trained: the steps moved them away from the initial weights.
    assert seen[0]["moved"] and seen[0]["moved"] == seen[1]["moved"]

    # The camera preset's BatchNorm under DDP in 0.7.1: plain per-rank BatchNorm2d, no SyncBatchNorm;
    # the running statistics are rank-local (DDP broadcasts rank 0's buffers before each forward,
    # then each rank's forward updates them with its own batch), so they end different on rank 1.
    assert all(s["batch_norm_classes"] == ["BatchNorm2d"] for s in seen)
    running = [k for k in state[0] if k.endswith(("running_mean", "running_var"))]
    assert running and all(not torch.equal(state[0][k], state[1][k]) for k in running)

    # The checkpoint holds rank 0's model: its weights and its running statistics.
    saved = load_file(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")
    assert set(saved) <= set(state[0]) and set(params) <= set(saved)
    assert all(torch.equal(saved[k], state[0][k]) for k in saved)
    assert any(not torch.equal(saved[k], state[1][k]) for k in running if k in saved)
