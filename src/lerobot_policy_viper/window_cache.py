"""Data windows at memory speed: in-memory columns behind LeRobot 0.6.1's window queries.

LeRobot 0.6.1 reads every delta-timestamp window of a sample through the Arrow-backed
`hf_dataset` (`DatasetReader._query_hf_dataset`: `hf_dataset[key][indices]`, one formatted row
per index, then `torch.stack`), and reads the timestamps of video windows the same way, whole
rows at a time (`_get_query_timestamps`). For a Viper state-preset sample (a 100-step state and
environment-state window and 50 actions, a few kB) that costs milliseconds per sample and keeps a
data-loader worker busy on a 2-core machine, for data that fits in memory thousands of times over.

`install()` replaces those two methods, for the release series in `PATCHED_VERSIONS` only, by
lookups into one torch tensor per numeric column, built on first use in each process from the
same `hf_dataset` with LeRobot's own formatting, so every value is bit-identical to LeRobot's
(`tests/test_window_cache.py` compares whole datasets). Image columns (PNG storage), video keys
and columns larger than `MAX_COLUMN_BYTES` keep LeRobot's path. It applies to every policy trained
in a process that imports the plugin (ACT and DP too, so comparisons share one data path), and
in every DataLoader worker that reads such a dataset: `lerobot-train` starts its workers with
"spawn", and a spawned worker never imports the plugin, so `install()` also makes a pickled
`DatasetReader` carry a hook whose unpickling installs the cache in the worker before the first
sample is read (`WorkerHook`). Set `LEROBOT_POLICY_VIPER_WINDOW_CACHE=0` to keep LeRobot's own
reader; set `LEROBOT_POLICY_VIPER_WINDOW_CACHE_TRACE` to a folder to have every process that
serves a window from the cache write `<pid>.json` there once (which processes use it).
"""

import functools
import logging
import math
import os

import torch

MAX_COLUMN_BYTES = 2**30  # a column is cached only if it takes at most this much memory
NUMERIC_DTYPES = ("float32", "float64", "int64", "int32", "int16", "int8", "uint8", "bool")
ENV_SWITCH = "LEROBOT_POLICY_VIPER_WINDOW_CACHE"
ENV_TRACE = "LEROBOT_POLICY_VIPER_WINDOW_CACHE_TRACE"
_MARK = "_viper_window_cache"
_HOOK = "_viper_window_cache_hook"


class ColumnCache:
    """Numeric columns of one `hf_dataset` as torch tensors (rows in `hf_dataset` order), built
    lazily per key. `column(key)` is None for a key LeRobot's path must serve."""

    def __init__(self, hf_dataset, features: dict):
        self.hf_dataset = hf_dataset
        self.features = features
        self.columns: dict[str, torch.Tensor | None] = {}

    def cacheable(self, key: str) -> bool:
        ft = self.features.get(key)
        if ft is None or ft["dtype"] not in NUMERIC_DTYPES:
            return False
        itemsize = torch.empty((), dtype=getattr(torch, ft["dtype"])).element_size()
        return len(self.hf_dataset) * itemsize * math.prod(ft.get("shape") or (1,)) <= MAX_COLUMN_BYTES

    def column(self, key: str) -> torch.Tensor | None:
        if key not in self.columns:
            # LeRobot's own formatting (hf_transform_to_torch) of every row, stacked once.
            # (through a one-column view: `hf_dataset[key]` would decode whole rows, images included).
            self.columns[key] = (torch.stack(self.hf_dataset.select_columns(key)[:][key]) if self.cacheable(key)
                                 else None)
        return self.columns[key]


def columns_of(reader) -> ColumnCache:
    """The reader's column cache, rebuilt whenever its `hf_dataset` is replaced (e.g. a reload)."""
    cache = getattr(reader, _MARK, None)
    if cache is None or cache.hf_dataset is not reader.hf_dataset:
        cache = ColumnCache(reader.hf_dataset, reader._meta.features)
        setattr(reader, _MARK, cache)
    return cache


def _relative(reader, indices: list[int]) -> list[int]:
    mapping = reader._absolute_to_relative_idx
    return indices if mapping is None else [mapping[i] for i in indices]


@functools.cache
def _trace_served() -> None:
    """Once per process: `<pid>.json` in the `LEROBOT_POLICY_VIPER_WINDOW_CACHE_TRACE` folder."""
    folder = os.environ.get(ENV_TRACE)
    if folder:
        import json
        import multiprocessing

        os.makedirs(folder, exist_ok=True)
        with open(os.path.join(folder, f"{os.getpid()}.json"), "w") as f:
            json.dump({"pid": os.getpid(), "process": multiprocessing.current_process().name}, f)


def query_hf_dataset(original, reader, query_indices_per_item: list[dict[str, list[int]] | None]) -> list[dict]:
    """`DatasetReader._query_hf_dataset` (batched: one query dict, or None, per item) with cached
    columns; the keys no column serves go to `original`, in one batched call."""
    _trace_served()
    cache = columns_of(reader)
    video_keys = set(reader._meta.video_keys)  # a property that rebuilds its list on every access
    results, rests = [], []
    for query_indices in query_indices_per_item:
        result, rest = {}, {}
        for key, indices in (query_indices or {}).items():
            if key in video_keys:
                continue
            column = cache.column(key)
            if column is None:
                rest[key] = indices
            else:
                result[key] = column[_relative(reader, indices)]
        results.append(result)
        rests.append(rest)
    if any(rests):
        for result, rest in zip(results, original(reader, [r or None for r in rests]), strict=True):
            result.update(rest)
    return results


def get_query_timestamps(original, reader, current_ts: list[float],
                         query_indices_per_item: list[dict[str, list[int]] | None]) -> list[dict]:
    """`DatasetReader._get_query_timestamps` (batched) reading the cached timestamp column."""
    timestamps = columns_of(reader).column("timestamp")
    if timestamps is None:
        return original(reader, current_ts, query_indices_per_item)
    video_keys = reader._meta.video_keys
    return [
        {key: timestamps[_relative(reader, q[key])].tolist() if q is not None and key in q else [current_ts[i]]
         for key in video_keys}
        for i, q in enumerate(query_indices_per_item)
    ]


# The methods the cache replaces, with the parameters it implements (LeRobot 0.7's batched reads).
REPLACED = {"_query_hf_dataset": ("self", "query_indices_per_item"),
            "_get_query_timestamps": ("self", "current_ts", "query_indices_per_item")}


def unsupported_reason(reader_cls=None) -> str | None:
    """Why the installed LeRobot's `DatasetReader` is not the one this cache implements (None if
    it is): each replaced method must take the batched parameters of `REPLACED`."""
    import inspect

    if reader_cls is None:
        from lerobot.datasets.dataset_reader import DatasetReader as reader_cls
    for name, params in REPLACED.items():
        method = getattr(reader_cls, name, None)
        method = getattr(method, "original", method)  # ours, installed before: check what it wraps
        if method is None:
            return f"DatasetReader.{name} does not exist"
        found = tuple(inspect.signature(method).parameters)
        if found != params:
            return f"DatasetReader.{name}{found} is not {name}{params}, the batched read the cache implements"
    return None


def _install_in_worker() -> None:
    """What unpickling a `WorkerHook` runs: the window and frame caches in this process too
    (checked and switchable as their `install`s). Returns None, the value the unpickled
    reader's hook attribute gets."""
    from . import frame_cache

    install()
    frame_cache.install()


class WorkerHook:
    """Travels inside every pickled `DatasetReader` (a DataLoader worker's copy of the dataset);
    unpickling it in a process that never imported the plugin installs the cache there."""

    def __reduce__(self):
        return (_install_in_worker, ())


def reader_state(original, reader) -> dict:
    """`DatasetReader.__getstate__` while the cache is installed: the reader's state (`original`'s,
    or its attributes) without its column cache and open frame files (each process opens its own
    on first use), plus a `WorkerHook`."""
    from .frame_cache import _MARK as FRAMES

    state = dict(reader.__dict__ if original is None else original(reader))
    state.pop(_MARK, None)
    state.pop(FRAMES, None)
    state[_HOOK] = WorkerHook()
    return state


def _patched(replacement, current, mark: str = _MARK):
    """A method calling `replacement(current, self, ...)`, with `.original` and the `mark` flag
    by which install and uninstall recognise it (the frame cache uses its own mark)."""
    @functools.wraps(current)
    def method(self, *args, **kwargs):
        return replacement(current, self, *args, **kwargs)

    method.original = current
    setattr(method, mark, True)
    return method


def install() -> bool:
    """Serve LeRobot's window queries from in-memory columns if its `DatasetReader` reads them the
    way the cache implements (`unsupported_reason`; otherwise it logs why and leaves LeRobot's
    reader alone) and `LEROBOT_POLICY_VIPER_WINDOW_CACHE` is not "0"; True if active."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return False
    reason = unsupported_reason()
    if reason is not None:
        logging.getLogger(__name__).warning("lerobot_policy_viper: window cache not installed: %s", reason)
        return False
    from lerobot.datasets.dataset_reader import DatasetReader

    for name, replacement in (("_query_hf_dataset", query_hf_dataset), ("_get_query_timestamps", get_query_timestamps)):
        current = getattr(DatasetReader, name)
        if not getattr(current, _MARK, False):
            setattr(DatasetReader, name, _patched(replacement, current))
    current = vars(DatasetReader).get("__getstate__")  # None: pickled through object's default
    if not getattr(current, _MARK, False):
        DatasetReader.__getstate__ = _patched(reader_state, current)
    logging.debug("lerobot_policy_viper: in-memory window cache installed")
    return True


def uninstall() -> None:
    """Restore LeRobot's own methods (tests and benchmarks compare both paths)."""
    from lerobot.datasets.dataset_reader import DatasetReader

    for name in ("_query_hf_dataset", "_get_query_timestamps"):
        current = getattr(DatasetReader, name)
        if getattr(current, _MARK, False):
            setattr(DatasetReader, name, current.original)
    getstate = vars(DatasetReader).get("__getstate__")
    if getattr(getstate, _MARK, False):
        if getstate.original is None:
            del DatasetReader.__getstate__
        else:
            DatasetReader.__getstate__ = getstate.original
