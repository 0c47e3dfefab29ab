"""`huggingface_hub.HfApi` with the network replaced by a folder, for tests of hub pushes.

`install(dest)` patches the `HfApi` methods LeRobot 0.7.1's publishing path and the plugin call
(`create_repo`, `upload_folder`, `upload_file`, `create_branch`, `create_tag`) and
`RepoCard.validate` (a card is validated here by parsing its YAML header instead of posting it to
the hub). Each upload copies the files it would send (its allow / ignore patterns applied) into
`dest/<repo_id>/` (`dest/<repo_id>@<branch>/` for another branch), merged as the hub merges
commits, and appends the call, with the files it sent, to `dest/calls.json`. Any other hub call
still fails (the tests run with HF_HUB_OFFLINE=1). Returns a function that undoes the patch.
Usable in-process and, through `SHIM`, in a subprocess running a real command line.
"""

import fnmatch
import io
import json
import shutil
from pathlib import Path

import yaml
from huggingface_hub import HfApi, RepoCard
from huggingface_hub.hf_api import CommitInfo, RepoUrl

PATCHED = ("create_repo", "upload_folder", "upload_file", "create_branch", "create_tag")


def _matches(path: str, patterns) -> bool:
    return any(fnmatch.fnmatch(path, p) for p in ([patterns] if isinstance(patterns, str) else patterns))


def calls(dest: Path) -> list[dict]:
    log = Path(dest) / "calls.json"
    return json.loads(log.read_text()) if log.is_file() else []


def install(dest: Path):
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    saved = {name: getattr(HfApi, name) for name in PATCHED}, RepoCard.validate

    def record(call: dict) -> None:
        (dest / "calls.json").write_text(json.dumps([*calls(dest), call], indent=1))

    def repo_dir(repo_id, revision):
        return dest / (repo_id if revision in (None, "main") else f"{repo_id}@{revision}")

    def commit(repo_id):
        return CommitInfo(commit_url=f"https://huggingface.co/{repo_id}/commit/{'0' * 40}", commit_message="",
                          commit_description="", oid="0" * 40)

    def create_repo(self, repo_id, *, private=None, exist_ok=False, repo_type=None, **kwargs):
        record({"call": "create_repo", "repo_id": repo_id, "private": private})
        return RepoUrl(f"https://huggingface.co/{repo_id}")

    def upload_folder(self, *, repo_id, folder_path, path_in_repo=None, allow_patterns=None, ignore_patterns=None,
                      revision=None, commit_message=None, **kwargs):
        folder, files = Path(folder_path), []
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            rel = path.relative_to(folder).as_posix()
            if (allow_patterns is None or _matches(rel, allow_patterns)) and not (
                    ignore_patterns and _matches(rel, ignore_patterns)):
                rel = f"{path_in_repo.strip('/')}/{rel}" if path_in_repo else rel
                target = repo_dir(repo_id, revision) / rel
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(path, target)
                files.append(rel)
        record({"call": "upload_folder", "repo_id": repo_id, "revision": revision, "files": files,
                "commit_message": commit_message})
        return commit(repo_id)

    def upload_file(self, *, path_or_fileobj, path_in_repo, repo_id, revision=None, commit_message=None, **kwargs):
        if isinstance(path_or_fileobj, bytes):
            data = path_or_fileobj
        elif isinstance(path_or_fileobj, (str, Path)):
            data = Path(path_or_fileobj).read_bytes()
        else:
            data = path_or_fileobj.read() if isinstance(path_or_fileobj, io.IOBase) else bytes(path_or_fileobj)
        target = repo_dir(repo_id, revision) / path_in_repo
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(data)
        record({"call": "upload_file", "repo_id": repo_id, "revision": revision, "files": [path_in_repo],
                "commit_message": commit_message})
        return commit(repo_id)

    def create_branch(self, repo_id, *, branch, **kwargs):
        record({"call": "create_branch", "repo_id": repo_id, "branch": branch})
        main, target = repo_dir(repo_id, None), repo_dir(repo_id, branch)
        if main.is_dir() and not target.exists():
            shutil.copytree(main, target)

    def create_tag(self, repo_id, *, tag, **kwargs):
        record({"call": "create_tag", "repo_id": repo_id, "tag": tag})

    def validate(self, repo_type=None):
        metadata = yaml.safe_load(str(self.content).split("---")[1])
        assert isinstance(metadata, dict) and metadata.get("library_name"), metadata

    for name, fn in zip(PATCHED, (create_repo, upload_folder, upload_file, create_branch, create_tag), strict=True):
        setattr(HfApi, name, fn)
    RepoCard.validate = validate

    def uninstall() -> None:
        for name, fn in saved[0].items():
            setattr(HfApi, name, fn)
        RepoCard.validate = saved[1]

    return uninstall


# Run a console script's main() (or, with a .py path, a script) with the capture installed:
# python -c SHIM <dest> <module or script> <args...>
SHIM = """
import sys
sys.path.insert(0, {tests!r})
import hub_capture
hub_capture.install(sys.argv[1])
import importlib, runpy
module = sys.argv[2]
sys.argv = [module, *sys.argv[3:]]
if module.endswith(".py"):
    runpy.run_path(module, run_name="__main__")
else:
    importlib.import_module(module).main()
"""
