"""Viper on the Hugging Face hub, through LeRobot 0.7.1's own publishing path.

`lerobot-train --policy.push_to_hub=true --policy.repo_id=<you>/<name>` ends with LeRobot's
`lerobot.common.train_utils.publish_trained_model`, which commits, in order: the policy
(`ViperPolicy.push_to_hub`: config.json, model.safetensors), the pre- and post-processors (their
json files and the normalisation statistics), then a sidecar commit with train_config.json and
LeRobot's model card (README.md). 0.7.1 renders that card with the free function
`generate_model_card` from one fixed template whose description is chosen by policy type from a
list of LeRobot's own policies; it consults nothing a plugin provides (no method, class attribute
or template of the policy or its config). So the plugin replaces README.md with one more commit
right after the sidecar commit: LeRobot's card, rendered by LeRobot's `generate_model_card`, with
Viper's description (what it is, that `lerobot_policy_viper` must be installed to load it, the
paper) in place of the generic line, the command that trained it, and Viper's citation before
LeRobot's.

How that commit is placed after LeRobot's (no LeRobot function is replaced):
`ViperPolicy.push_to_hub`, called by `publish_trained_model` for the first commit, recognises the
call (its caller is `train_utils._push_bundle`), renders the card from that call's training config
and dataset metadata, and queues it (`_PENDING`). The queue is flushed when
`publish_trained_model` logs its "Model pushed to <url>" line (the line LeRobot keeps as a contract
for `lerobot.jobs`), or, from Python (`push_policy`, `push_checkpoint`), as soon as
`publish_trained_model` returns; an `atexit` hook flushes anything still queued (logging above
INFO).

`ViperPolicy.push_to_hub(repo_id, train_config=..., preprocessor=..., postprocessor=...)` and
`push_checkpoint(folder, repo_id)` go through `publish_trained_model` as lerobot-train does.
"""

import atexit
import logging
import shlex
import sys
import threading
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
CARD_COMMIT_MESSAGE = "Upload the Viper model card"
TRAIN_AGAIN = "lerobot-train --config_path=train_config.json"  # train_config.json from this repo

_PENDING: dict[tuple[str, str | None], str] = {}  # (repo_id, branch) -> README.md text
_LOCK = threading.Lock()
_HOOKED = False


# --------------------------------------------------------------------------- the card
def training_command(argv: list[str] | None = None) -> str | None:
    """The lerobot-train command line of this process (console script or `-m` module), else None."""
    argv = sys.argv if argv is None else argv
    if not argv or not any(n in Path(argv[0]).name for n in ("lerobot-train", "lerobot_train")):
        return None
    return shlex.join(["lerobot-train", *argv[1:]])


def with_viper_text(card, command: str | None = None):
    """LeRobot's model card with Viper's description in place of the generic line, a "Training
    command" section (the command that trained it, or how to train again from train_config.json)
    before "How to Get Started", and the paper's citation before LeRobot's."""
    text = card.text
    if GENERIC_LINE in text:
        text = text.replace(GENERIC_LINE, DESCRIPTION)
    else:  # another LeRobot version's template: put it under the title
        text = DESCRIPTION + "\n\n" + text
    if command:
        how = f"This policy was trained with:\n\n```bash\n{command}\n```\n\n"
    else:
        how = "This policy was trained from Python with the configuration in `train_config.json`.\n\n"
    how += f"To train again with the same configuration (`train_config.json` from this repo):\n\n```bash\n{TRAIN_AGAIN}\n```\n"
    section = f"## Training command\n\n{how}\n"
    start = "## How to Get Started with the Model"
    text = text.replace(start, section + start, 1) if start in text else f"{text}\n\n{section}"
    lerobot = "```bibtex\n@misc{cadene2024lerobot"
    if lerobot in text:  # "please cite the method linked in the description above, along with LeRobot:"
        text = text.replace(lerobot, f"{CITATION}\n\n{lerobot}", 1)
    else:
        text = f"{text}\n\n## Citation\n\n{CITATION}\n"
    card.text = text
    return card


def model_card(model_cfg, train_config=None, dataset_meta=None, command: str | None = None):
    """LeRobot 0.7.1's card (`train_utils.generate_model_card`, as `publish_trained_model` renders
    it) with Viper's text (`with_viper_text`)."""
    from lerobot.common.train_utils import generate_model_card

    return with_viper_text(generate_model_card(model_cfg, cfg=train_config, dataset_meta=dataset_meta), command)


def upload_card(text: str, repo_id: str, branch: str | None = None):
    """Commit README.md (`text`) to `repo_id`."""
    from huggingface_hub import HfApi

    return HfApi().upload_file(path_or_fileobj=text.encode(), path_in_repo="README.md", repo_id=repo_id,
                               repo_type="model", revision=branch, commit_message=CARD_COMMIT_MESSAGE)


# --------------------------------------------------------------------------- after LeRobot's commits
def publishing_call():
    """The frame of LeRobot's `train_utils._push_bundle` that called us, if any."""
    from lerobot.common import train_utils

    code = getattr(getattr(train_utils, "_push_bundle", None), "__code__", None)
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code is code:
            return frame
        frame = frame.f_back
    return None


def queue_card(policy, repo_id: str, branch: str | None) -> bool:
    """Called by `ViperPolicy.push_to_hub`: inside `publish_trained_model`, queue Viper's card for
    after LeRobot's sidecar commit (which uploads the generic one); True if queued."""
    frame = publishing_call()
    if frame is None:
        return False
    from lerobot.distributed import is_main_process

    if not is_main_process():
        return True
    local = frame.f_locals
    text = str(model_card(policy.config, local.get("cfg"), local.get("dataset_meta"), training_command()))
    with _LOCK:
        _PENDING[(repo_id, branch)] = text
    _install_hooks()
    return True


def flush_cards() -> None:
    """Upload the queued cards (each once)."""
    with _LOCK:
        pending = list(_PENDING.items())
        _PENDING.clear()
    for (repo_id, branch), text in pending:
        upload_card(text, repo_id, branch)
        logging.info(f"Viper model card pushed to https://huggingface.co/{repo_id}")


class _AfterPublish(logging.Handler):
    """Flushes the queue on `publish_trained_model`'s "Model pushed to <url>" line."""

    def emit(self, record: logging.LogRecord) -> None:
        if not _PENDING or record.module != "train_utils" or not str(record.msg).startswith("Model pushed to "):
            return
        try:
            flush_cards()
        except Exception:  # noqa: BLE001 - a logging handler must not raise; atexit cannot retry a failure
            logging.getLogger(__name__).exception("Could not push the Viper model card")


def _install_hooks() -> None:
    global _HOOKED
    if not _HOOKED:
        logging.getLogger().addHandler(_AfterPublish(level=logging.INFO))
        atexit.register(flush_cards)
        _HOOKED = True


# --------------------------------------------------------------------------- pushes from Python
def push_policy(policy, repo_id: str, train_config=None, dataset_meta=None, preprocessor=None,
                postprocessor=None, private: bool | None = None, **hub_kwargs) -> str:
    """Upload `policy` to `repo_id`; the repo URL.

    With `train_config` (a `TrainPipelineConfig`): LeRobot's `publish_trained_model`, as
    `lerobot-train --policy.push_to_hub=true` does (with the processors given), then Viper's card.
    Without: the policy commit alone (config.json, model.safetensors) and Viper's card, which then
    names no dataset."""
    from lerobot.common.train_utils import publish_trained_model
    from lerobot.policies.pretrained import PreTrainedPolicy

    policy.config.repo_id = repo_id
    if private is not None:
        policy.config.private = private
    if train_config is not None:
        train_config.policy.repo_id = repo_id
        train_config.policy.private = policy.config.private
        publish_trained_model(train_config, policy, preprocessor, postprocessor, dataset_meta)
        flush_cards()
        return f"https://huggingface.co/{repo_id}"
    PreTrainedPolicy.push_to_hub(policy, repo_id, private=policy.config.private, **hub_kwargs)
    upload_card(str(model_card(policy.config)), repo_id, hub_kwargs.get("branch"))
    return f"https://huggingface.co/{repo_id}"


def push_checkpoint(checkpoint: str | Path, repo_id: str, private: bool = False) -> str:
    """Push a saved `pretrained_model` folder through `publish_trained_model`: the policy, its
    pre/post-processors, its train config (and, for the card, the dataset's metadata when the
    dataset is on this machine) and Viper's card."""
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.policies.factory import make_pre_post_processors

    from .modeling_viper import ViperPolicy

    checkpoint = Path(checkpoint)
    if not (checkpoint / "config.json").is_file():
        raise FileNotFoundError(f"{checkpoint} is not a saved policy (no config.json); pass a pretrained_model folder.")
    policy = ViperPolicy.from_pretrained(checkpoint)
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    if not (checkpoint / "train_config.json").is_file():
        url = policy.push_to_hub(repo_id, private=private)
        pre.push_to_hub(repo_id, private=private)
        post.push_to_hub(repo_id, private=private)
        return url
    train_config = TrainPipelineConfig.from_pretrained(checkpoint)
    return policy.push_to_hub(repo_id, train_config=train_config, dataset_meta=_local_dataset_meta(train_config),
                              preprocessor=pre, postprocessor=post, private=private)


def _local_dataset_meta(train_config):
    """The training dataset's metadata if it is on this machine (its root exists), else None."""
    root = getattr(getattr(train_config, "dataset", None), "root", None)
    if root is None or not (Path(root) / "meta" / "info.json").is_file():
        return None
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata(train_config.dataset.repo_id, root=root)

