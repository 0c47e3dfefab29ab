"""Shared fixtures (helpers are in helpers.py)."""

import os
import tempfile

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
# The frame cache's files of the tests' datasets (and their subprocesses'), not in the user's cache.
os.environ.setdefault("LEROBOT_POLICY_VIPER_FRAME_CACHE_DIR", tempfile.mkdtemp(prefix="viper_test_frames_"))

import pytest  # noqa: E402
from helpers import make_tiny_dataset  # noqa: E402


@pytest.fixture(scope="session")
def tiny_dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    make_tiny_dataset(root)
    return root
