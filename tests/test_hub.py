"""Hub pushes, offline: the upload is captured at `HfApi` (tests/hub_capture.py) and loaded back."""

import json
import sys

import pytest
import torch
from helpers import ROOT, run, small_cli_flags
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_pre_post_processors

import hub_capture
from lerobot_policy_viper import hub
from lerobot_policy_viper.modeling_viper import ViperPolicy

TESTS = str(ROOT / "tests")
POLICY_FILES = {"config.json", "model.safetensors", "train_config.json", "README.md"}
PROCESSOR_FILES = {"policy_preprocessor.json", "policy_postprocessor.json"}


def actions(checkpoint, dataset_root, steps=4) -> torch.Tensor:
    """Actions of a saved policy (with its own processors) along the first frames of the dataset."""
    torch.manual_seed(0)
    policy = ViperPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    frames = LeRobotDataset(repo_id="local/tiny", root=dataset_root)
    policy.reset()
    out = []
    for i in range(steps):
        item = frames[i]
        out.append(post(policy.select_action(pre({k: item[k] for k in policy.config.input_features}))))
    return torch.cat(out)


def check_upload(repo, dataset_repo_id: str) -> None:
    files = {p.name for p in repo.iterdir()}
    assert POLICY_FILES | PROCESSOR_FILES <= files, sorted(files)
    assert any(f.startswith("policy_preprocessor_step_") and f.endswith(".safetensors") for f in files)  # stats
    card = (repo / "README.md").read_text()
    header = card.split("---")[1]
    for tag in ("lerobot", "robotics", "viper"):
        assert f"- {tag}" in header, tag
    assert f"datasets: {dataset_repo_id}" in header
    assert hub.PAPER_URL in card and "@misc{viper" in card and "lerobot_policy_viper" in card
    assert card.index("@misc{viper") < card.index("@misc{cadene2024lerobot")  # Viper's citation, then LeRobot's
    assert json.loads((repo / "config.json").read_text())["type"] == "viper"
    assert json.loads((repo / "train_config.json").read_text())["dataset"]["repo_id"] == dataset_repo_id


@pytest.fixture(scope="module")
def pushed_by_lerobot_train(tmp_path_factory, tiny_dataset_root):
    """The real lerobot-train with --policy.push_to_hub=true, its HfApi captured."""
    tmp = tmp_path_factory.mktemp("push")
    out, captured = tmp / "train", tmp / "hub"
    run([sys.executable, "-c", hub_capture.SHIM.format(tests=TESTS), captured, "lerobot.scripts.lerobot_train",
         "--dataset.repo_id=local/tiny", f"--dataset.root={tiny_dataset_root}", "--policy.type=viper",
         *small_cli_flags({"push_to_hub": "true", "repo_id": "someone/viper_tiny"}), "--steps=2", "--batch_size=2",
         "--num_workers=0", "--save_freq=2", "--log_freq=1", f"--output_dir={out}", "--wandb.enable=false"])
    return out / "checkpoints" / "last" / "pretrained_model", captured


@pytest.mark.slow
def test_lerobot_train_push_to_hub_uploads_what_lerobot_uploads_and_loads_back(pushed_by_lerobot_train,
                                                                             tiny_dataset_root):
    checkpoint, captured = pushed_by_lerobot_train
    repo = captured / "someone" / "viper_tiny"
    check_upload(repo, "local/tiny")
    calls = json.loads((captured / "calls.json").read_text())
    assert [c["call"] for c in calls].count("upload_folder") == 3  # policy, preprocessor, postprocessor
    torch.testing.assert_close(actions(repo, tiny_dataset_root), actions(checkpoint, tiny_dataset_root), rtol=0, atol=0)


@pytest.mark.slow
def test_the_example_pushes_a_checkpoint_the_same_way(pushed_by_lerobot_train, tiny_dataset_root, tmp_path):
    """examples/push_to_hub.py on the checkpoint lerobot-train saved: the same files, the same actions."""
    checkpoint, _ = pushed_by_lerobot_train
    captured = tmp_path / "hub"
    run([sys.executable, "-c", hub_capture.SHIM.format(tests=TESTS).replace(
        "importlib.import_module(module).main()", "runpy.run_path(module, run_name='__main__')"),
        captured, ROOT / "examples" / "push_to_hub.py", "--checkpoint", checkpoint, "--repo-id", "someone/viper_again"])
    repo = captured / "someone" / "viper_again"
    check_upload(repo, "local/tiny")
    torch.testing.assert_close(actions(repo, tiny_dataset_root), actions(checkpoint, tiny_dataset_root), rtol=0, atol=0)


def test_push_to_hub_without_a_train_config_uploads_the_policy_and_its_card(tmp_path):
    from helpers import small_config

    hub_capture.install(tmp_path / "hub")
    policy = ViperPolicy(small_config())
    url = policy.push_to_hub("someone/viper_bare", private=True)
    repo = tmp_path / "hub" / "someone" / "viper_bare"
    assert url == "https://huggingface.co/someone/viper_bare"
    assert {"config.json", "model.safetensors", "README.md"} <= {p.name for p in repo.iterdir()}
    assert "@misc{viper" in (repo / "README.md").read_text()
    calls = json.loads((tmp_path / "hub" / "calls.json").read_text())
    assert calls[0] == {"call": "create_repo", "repo_id": "someone/viper_bare", "private": True}
    loaded = ViperPolicy.from_pretrained(repo)
    for a, b in zip(loaded.state_dict().values(), policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(FileNotFoundError, match="no config.json"):
        hub.push_checkpoint(tmp_path, "someone/nothing")
