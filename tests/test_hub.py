"""Hub pushes through LeRobot 0.7.1's `publish_trained_model`, offline: the hub client (`HfApi`) is
captured into a folder (tests/hub_capture.py); the commits, the files each sends, Viper's model
card and the actions of the policy loaded back from the uploaded files are checked."""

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
SIDECAR = "Upload model card and train config"  # publish_trained_model's last commit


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


def expected_commits(checkpoint) -> list[tuple[str, list[str], str]]:
    """(call, files, commit message) of publish_trained_model's commits and Viper's card, in order."""
    (pre_stats,) = sorted(p.name for p in checkpoint.glob("policy_preprocessor_step_*.safetensors"))
    (post_stats,) = sorted(p.name for p in checkpoint.glob("policy_postprocessor_step_*.safetensors"))
    return [("upload_folder", ["config.json", "model.safetensors"], "Upload policy"),
            ("upload_folder", ["policy_preprocessor.json", pre_stats], "Upload DataProcessorPipeline"),
            ("upload_folder", ["policy_postprocessor.json", post_stats], "Upload DataProcessorPipeline"),
            ("upload_folder", ["README.md", "train_config.json"], SIDECAR),
            ("upload_file", ["README.md"], hub.CARD_COMMIT_MESSAGE)]


def check_upload(captured, repo_id: str, checkpoint, dataset_repo_id: str) -> str:
    """The exact commits and files, the repo = the saved pretrained_model folder + README.md (no
    optimizer state, training state or caches); the card's text. Returns the card."""
    calls = hub_capture.calls(captured)
    uploads = [(c["call"], c["files"], c["commit_message"]) for c in calls if c["call"].startswith("upload")]
    assert uploads == expected_commits(checkpoint)
    assert {c["repo_id"] for c in calls} == {repo_id} and {c.get("revision") for c in calls if "files" in c} == {None}
    repo = captured / repo_id
    files = sorted(p.relative_to(repo).as_posix() for p in repo.rglob("*") if p.is_file())
    assert files == sorted([p.name for p in checkpoint.iterdir()] + ["README.md"]), files
    assert not any(w in f for f in files for w in ("optimizer", "training_state", "rng_state", "cache")), files
    assert json.loads((repo / "config.json").read_text())["type"] == "viper"
    assert json.loads((repo / "train_config.json").read_text())["dataset"]["repo_id"] == dataset_repo_id

    card = (repo / "README.md").read_text()
    header = card.split("---")[1]
    for tag in ("lerobot", "robotics", "viper"):
        assert f"- {tag}" in header, tag
    assert f"datasets: {dataset_repo_id}" in header and "library_name: lerobot" in header
    assert hub.DESCRIPTION in card and hub.GENERIC_LINE not in card  # Viper's description, not the generic line
    assert f"]({hub.PAPER_URL})" in card and "lerobot_policy_viper" in card
    assert f"## Training Dataset\n\n- **Repository:** [{dataset_repo_id}]" in card  # LeRobot's dataset section
    assert card.index("@misc{viper") < card.index("@misc{cadene2024lerobot")  # Viper's citation, then LeRobot's
    assert card.index("## Training command") < card.index("## How to Get Started")
    assert f"```bash\n{hub.TRAIN_AGAIN}\n```" in card
    return card


@pytest.fixture(scope="module")
def pushed_by_lerobot_train(tmp_path_factory, tiny_dataset_root):
    """The real lerobot-train with --policy.push_to_hub=true, its HfApi captured."""
    tmp = tmp_path_factory.mktemp("push")
    out, captured = tmp / "train", tmp / "hub"
    args = ["--dataset.repo_id=local/tiny", f"--dataset.root={tiny_dataset_root}", "--policy.type=viper",
            *small_cli_flags({"push_to_hub": "true", "repo_id": "someone/viper_tiny"}), "--steps=1",
            "--batch_size=2", "--num_workers=0", "--save_freq=1", "--log_freq=1", f"--output_dir={out}",
            "--trackio.enable=false"]
    run([sys.executable, "-c", hub_capture.SHIM.format(tests=TESTS), captured, "lerobot.scripts.lerobot_train",
         *args])
    return out / "checkpoints" / "last" / "pretrained_model", captured, args


@pytest.mark.slow
def test_lerobot_train_push_to_hub_publishes_with_viper_card_and_loads_back(pushed_by_lerobot_train,
                                                                          tiny_dataset_root):
    checkpoint, captured, args = pushed_by_lerobot_train
    card = check_upload(captured, "someone/viper_tiny", checkpoint, "local/tiny")
    command = card.split("This policy was trained with:\n\n```bash\n")[1].split("\n```")[0]
    assert command.startswith("lerobot-train --dataset.repo_id=local/tiny ")
    assert "--policy.push_to_hub=true" in command and "--policy.repo_id=someone/viper_tiny" in command
    assert command == hub.training_command(["lerobot-train", *args])
    repo = captured / "someone" / "viper_tiny"
    torch.testing.assert_close(actions(repo, tiny_dataset_root), actions(checkpoint, tiny_dataset_root), rtol=0, atol=0)


@pytest.mark.slow
def test_the_example_pushes_a_checkpoint_through_publish_trained_model(pushed_by_lerobot_train, tiny_dataset_root,
                                                                       tmp_path):
    """examples/push_to_hub.py (hub.push_checkpoint) on the checkpoint lerobot-train saved: the same
    commits and files, Viper's card, the same actions."""
    checkpoint, _, _ = pushed_by_lerobot_train
    captured = tmp_path / "hub"
    run([sys.executable, "-c", hub_capture.SHIM.format(tests=TESTS), captured, ROOT / "examples" / "push_to_hub.py",
         "--checkpoint", checkpoint, "--repo-id", "someone/viper_again"])
    card = check_upload(captured, "someone/viper_again", checkpoint, "local/tiny")
    assert "trained from Python with the configuration in `train_config.json`" in card
    repo = captured / "someone" / "viper_again"
    torch.testing.assert_close(actions(repo, tiny_dataset_root), actions(checkpoint, tiny_dataset_root), rtol=0, atol=0)


def test_push_to_hub_without_a_train_config_uploads_the_policy_and_its_card(tmp_path):
    from helpers import small_config

    uninstall = hub_capture.install(tmp_path / "hub")
    try:
        policy = ViperPolicy(small_config())
        url = policy.push_to_hub("someone/viper_bare", private=True)
        with pytest.raises(FileNotFoundError, match="no config.json"):
            hub.push_checkpoint(tmp_path, "someone/nothing")
    finally:
        uninstall()
    repo = tmp_path / "hub" / "someone" / "viper_bare"
    assert url == "https://huggingface.co/someone/viper_bare"
    assert sorted(p.name for p in repo.iterdir()) == ["README.md", "config.json", "model.safetensors"]
    card = (repo / "README.md").read_text()
    assert hub.DESCRIPTION in card and "@misc{viper" in card and hub.GENERIC_LINE not in card
    calls = hub_capture.calls(tmp_path / "hub")
    assert calls[0] == {"call": "create_repo", "repo_id": "someone/viper_bare", "private": True}
    assert [c["call"] for c in calls] == ["create_repo", "upload_folder", "upload_file"]
    assert not hub._PENDING  # nothing left for atexit
    loaded = ViperPolicy.from_pretrained(repo)
    for a, b in zip(loaded.state_dict().values(), policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)
