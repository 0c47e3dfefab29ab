"""Viper on the Hugging Face hub: the upload LeRobot makes for its own policies (config.json,
model.safetensors, train_config.json, a model card; the processors push beside them), with a
model card that says what Viper is, that `lerobot_policy_viper` must be installed to load it, and
how to cite the paper.

`lerobot-train --policy.push_to_hub=true --policy.repo_id=<you>/<name>` goes through LeRobot's
`PreTrainedPolicy.push_model_to_hub` (which calls `ViperPolicy.generate_model_card`);
`ViperPolicy.push_to_hub(repo_id, train_config=...)` makes the same upload from Python, and
`push_checkpoint` pushes a saved `pretrained_model` folder with its processors.
"""

import tempfile
from pathlib import Path

PAPER_URL = "https://cheng122.github.io/Viper"
DESCRIPTION = (
    f"[Viper]({PAPER_URL}) (Verifiable Imitation Learning Policy for Efficient Robotic Manipulation) "
    "treats imitation as nonlinear model-predictive tracking: one bidirectional transformer reads the "
    "recent proprioceptive states, camera features (or environment states) and N action queries, and "
    "predicts the next N states, the camera features at sparse future steps and N actions; the robot "
    "executes the first mu actions and plans again.\n\n"
    "Loading it needs the LeRobot plugin `lerobot_policy_viper` installed next to LeRobot "
    "(`pip install lerobot_policy_viper`); then `lerobot-eval --policy.path=<this repo>` works as for "
    "LeRobot's own policies."
)
CITATION = """```bibtex
@misc{viper,
    title = {Viper: Verifiable Imitation Learning Policy for Efficient Robotic Manipulation},
    howpublished = "\\url{https://cheng122.github.io/Viper}"
}
```"""
GENERIC_LINE = "This is a **viper** policy trained with [LeRobot](https://github.com/huggingface/lerobot)."
UPLOADED = ["*.safetensors", "*.json", "*.yaml", "*.md"]  # what LeRobot's push_model_to_hub uploads


def with_viper_text(card):
    """LeRobot's model card with Viper's description in place of the generic line and the paper's
    citation before LeRobot's."""
    text = card.text
    if GENERIC_LINE in text:
        text = text.replace(GENERIC_LINE, DESCRIPTION)
    else:  # another LeRobot version's template: put it under the title
        text = DESCRIPTION + "\n\n" + text
    marker = "## Citation"
    viper = f"Viper:\n\n{CITATION}\n\nLeRobot:\n"
    card.text = text.replace(marker, f"{marker}\n\n{viper}", 1) if marker in text else f"{text}\n\n{marker}\n\n{CITATION}\n"
    return card


def push_policy(policy, repo_id: str, train_config=None, dataset_meta=None, private: bool | None = None) -> str:
    """Upload `policy` to `repo_id` as `lerobot-train --policy.push_to_hub=true` does; the URL.

    With `train_config` (a `TrainPipelineConfig`) it is LeRobot's own `push_model_to_hub`;
    without, the same upload without train_config.json (the card then names no dataset)."""
    from huggingface_hub import HfApi

    policy.config.repo_id = repo_id
    if private is not None:
        policy.config.private = private
    if train_config is not None:
        train_config.policy.repo_id = repo_id
        policy.push_model_to_hub(train_config, dataset_meta=dataset_meta)
        return f"https://huggingface.co/{repo_id}"
    api = HfApi()
    repo_id = api.create_repo(repo_id=repo_id, private=policy.config.private, exist_ok=True).repo_id
    with tempfile.TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
        folder = Path(tmp) / repo_id
        policy.save_pretrained(folder)
        card = policy.generate_model_card(None, policy.config.type, policy.config.license, policy.config.tags)
        card.save(str(folder / "README.md"))
        info = api.upload_folder(repo_id=repo_id, repo_type="model", folder_path=folder,
                                 commit_message="Upload policy weights, config and readme", allow_patterns=UPLOADED)
    return info.repo_url.url


def push_checkpoint(checkpoint: str | Path, repo_id: str, private: bool = False) -> str:
    """Push a saved `pretrained_model` folder: the policy, its train config (and the dataset's
    metadata, for the card, when the dataset is on this machine) and its pre/post-processors."""
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.policies.factory import make_pre_post_processors

    from .modeling_viper import ViperPolicy

    checkpoint = Path(checkpoint)
    if not (checkpoint / "config.json").is_file():
        raise FileNotFoundError(f"{checkpoint} is not a saved policy (no config.json); pass a pretrained_model folder.")
    policy = ViperPolicy.from_pretrained(checkpoint)
    train_config = TrainPipelineConfig.from_pretrained(checkpoint) if (checkpoint / "train_config.json").is_file() else None
    policy.push_to_hub(repo_id, train_config=train_config, dataset_meta=_local_dataset_meta(train_config),
                       private=private)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    pre.push_to_hub(repo_id)
    post.push_to_hub(repo_id)
    return f"https://huggingface.co/{repo_id}"


def _local_dataset_meta(train_config):
    """The training dataset's metadata if it is on this machine (its root exists), else None."""
    root = getattr(getattr(train_config, "dataset", None), "root", None)
    if root is None or not (Path(root) / "meta" / "info.json").is_file():
        return None
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata(train_config.dataset.repo_id, root=root)
