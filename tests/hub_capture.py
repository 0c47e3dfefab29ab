"""`huggingface_hub.HfApi` with the network replaced by a folder, for tests of hub pushes.

`install(dest)` patches `HfApi.create_repo`, `HfApi.upload_folder` and `RepoCard.validate` (the
network calls LeRobot's pushes make; a card is validated here by parsing its YAML header): each upload copies the files it would send (its allow / ignore patterns applied) into
`dest/<repo_id>/`, merged as the hub merges commits, and appends the call to `dest/calls.json`.
Usable in-process and, through `SHIM`, in a subprocess running a real command line.
"""

import fnmatch
import json
import shutil
from pathlib import Path

import yaml
from huggingface_hub import HfApi, RepoCard
from huggingface_hub.hf_api import CommitInfo, RepoUrl


def _matches(path: str, patterns) -> bool:
    return any(fnmatch.fnmatch(path, p) for p in ([patterns] if isinstance(patterns, str) else patterns))


def install(dest: Path) -> None:
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    log = dest / "calls.json"

    def record(call: dict) -> None:
        calls = json.loads(log.read_text()) if log.is_file() else []
        log.write_text(json.dumps([*calls, call], indent=1))

    def create_repo(self, repo_id, *, private=None, exist_ok=False, **kwargs):
        record({"call": "create_repo", "repo_id": repo_id, "private": private})
        return RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(self, *, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, **kwargs):
        folder, files = Path(folder_path), []
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            rel = path.relative_to(folder).as_posix()
            if (allow_patterns is None or _matches(rel, allow_patterns)) and not (
                    ignore_patterns and _matches(rel, ignore_patterns)):
                target = dest / repo_id / rel
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(path, target)
                files.append(rel)
        record({"call": "upload_folder", "repo_id": repo_id, "files": files,
                "commit_message": kwargs.get("commit_message")})
        return CommitInfo(commit_url=f"https://huggingface.co/{repo_id}/commit/{'0' * 40}", commit_message="",
                          commit_description="", oid="0" * 40)

    def validate(self, repo_type=None):
        metadata = yaml.safe_load(str(self.content).split("---")[1])
        assert isinstance(metadata, dict) and metadata.get("library_name"), metadata

    HfApi.create_repo = create_repo
    HfApi.upload_folder = upload_folder
    RepoCard.validate = validate


# Run a console script's main() with the capture installed: python -c SHIM <dest> <module> <args...>
SHIM = """
import sys
sys.path.insert(0, {tests!r})
import hub_capture
hub_capture.install(sys.argv[1])
import importlib, runpy
module = sys.argv[2]
sys.argv = [module, *sys.argv[3:]]
importlib.import_module(module).main()
"""
