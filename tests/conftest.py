"""Shared fixtures (helpers are in helpers.py)."""

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
from helpers import make_tiny_dataset  # noqa: E402


@pytest.fixture(scope="session")
def tiny_dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "tiny"
    make_tiny_dataset(root)
    return root
