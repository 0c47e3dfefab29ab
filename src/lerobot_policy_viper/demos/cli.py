"""`viper-record`: record scripted demonstrations of a task into a LeRobotDataset.

    viper-record --task StackCube-v0 --episodes 50 --root data/stack_cube --image-size 96x128

The terminal shows the progress bar and the summary. What the video encoder and LeRobot's dataset
writer print while the episodes are encoded (SVT-AV1's banner for every episode, libav's muxer
notes, `datasets` progress bars) goes to a log file beside the dataset (`<root>.record.log`,
`--log` to choose it), or to the terminal with `--verbose`.
"""

import argparse
import contextlib
import ctypes
import os
import sys
from pathlib import Path

from ..tasks.constants import DEFAULT_RENDER_PROFILE, RENDER_PROFILES
from ..tasks.tasks import TASKS
from .recorder import RecordingConfig, record_dataset


def image_size(text: str) -> tuple[int, int] | None:
    if text.lower() in ("none", "0", ""):
        return None
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size must look like 480x640 or 'none', got {text!r}") from None
    return h, w


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="viper-record", description=__doc__.split("\n")[0])
    p.add_argument("--task", required=True, help=f"one of {', '.join(TASKS)}")
    p.add_argument("--episodes", type=int, default=50, help="successful episodes to keep (default 50)")
    p.add_argument("--root", type=Path, required=True, help="output dataset folder (must not exist)")
    p.add_argument("--repo-id", default="local/viper_aloha", help="dataset repo id (default local/viper_aloha)")
    p.add_argument("--image-size", type=image_size, default=(480, 640),
                   help="top camera HxW, or 'none' for a state-only dataset (default 480x640)")
    p.add_argument("--env-state", action=argparse.BooleanOptionalAction, default=None,
                   help="store observation.environment_state (object poses); default: only in state-only "
                        "recordings, since ACT/DP would use them as privileged input beside the camera")
    p.add_argument("--render-profile", choices=RENDER_PROFILES, default=DEFAULT_RENDER_PROFILE,
                   help="faithful: gym-aloha's look; fast: no shadows/multisampling (default)")
    p.add_argument("--storage", choices=("video", "image"), default="video", help="camera storage (default video)")
    p.add_argument("--seed", type=int, default=0, help="first seed; attempts use seed, seed+1, ...")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--max-attempts", type=int, default=None, help="give up after this many (default 3N+10)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    p.add_argument("--log", type=Path, default=None,
                   help="file for the encoder's and dataset writer's output (default: <root>.record.log)")
    p.add_argument("--verbose", action="store_true", help="show the encoder's output on the terminal instead")
    return p


@contextlib.contextmanager
def output_to(log: Path):
    """Send everything this process writes to its stdout and stderr file descriptors (C libraries
    included: the encoder writes there directly, not through Python) to `log`; yield a text
    stream on the terminal's stderr for the progress bar. Python's own streams are flushed first
    so nothing written before lands in the log, and the descriptors are restored on exit."""
    log.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    terminal = os.fdopen(os.dup(saved[2]), "w", buffering=1)
    try:
        with open(log, "ab") as f:
            for fd in saved:
                os.dup2(f.fileno(), fd)
            try:
                yield terminal
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                for fd, copy in saved.items():
                    os.dup2(copy, fd)
    finally:
        terminal.close()
        for copy in saved.values():
            os.close(copy)


def _interrupted(root) -> int:
    print(f"\nviper-record: interrupted; nothing was written to {root}. "
          "Run the same command again to restart (the same seeds give the same dataset).", file=sys.stderr)
    return 130


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        cfg = RecordingConfig(task=args.task, episodes=args.episodes, root=args.root, repo_id=args.repo_id,
                              image_size=args.image_size, env_state=args.env_state,
                              render_profile=args.render_profile, seed=args.seed,
                              workers=args.workers, storage=args.storage, overwrite=args.overwrite,
                              max_attempts=args.max_attempts)
        if args.verbose:
            summary = record_dataset(cfg)
        else:
            log = args.log or args.root.with_name(f"{args.root.name}.record.log")
            with output_to(log) as terminal:
                summary = record_dataset(cfg, progress_file=terminal)
    except ctypes.ArgumentError as e:  # Ctrl-C inside a ctypes call (EGL rendering) arrives wrapped
        if not isinstance(e.__context__, KeyboardInterrupt) and "KeyboardInterrupt" not in str(e):
            raise
        return _interrupted(args.root)
    except (ValueError, FileExistsError, RuntimeError) as e:
        print(f"viper-record: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return _interrupted(args.root)
    print(f"{summary.task}: kept {summary.kept} of {summary.attempts} attempts "
          f"(scripted success {summary.success_rate:.0%}), {summary.frames} frames in {summary.wall_s:.1f} s "
          f"({summary.frames_per_s:.0f} frames/s) -> {summary.root}")
    if summary.failed_seeds:
        print(f"failed seeds: {summary.failed_seeds}")
    if not args.verbose:
        print(f"encoder and dataset-writer output: {log}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
