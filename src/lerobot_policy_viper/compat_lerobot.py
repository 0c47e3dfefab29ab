"""Make LeRobot 0.6.1 honour per-modality delta indices, as LeRobot's main branch does.

LeRobot 0.6.1's `resolve_delta_timestamps` applies `observation_delta_indices` to every
`observation.*` key, cameras included: Viper's dense proprio window (-49..+50) would then decode
100 camera frames per sample although the model uses 10. LeRobot's main branch reads optional
`state_observation_delta_indices` (for `observation.state`) and `image_observation_delta_indices`
(for `observation.image*`) and keeps `observation_delta_indices` for the other keys. This module
installs that resolver in place of 0.6.1's, only for LeRobot versions known to lack it; configs
without the optional properties resolve exactly as before.
"""

import functools
import logging

from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_PREFIX, OBS_STATE, REWARD
from packaging.version import Version

PATCHED_VERSIONS = ("0.6",)  # release series whose resolver lacks per-modality indices
_MARK = "_viper_per_modality"


def resolve_delta_timestamps(cfg, ds_meta, rename_map: dict[str, str] | None = None) -> dict[str, list] | None:
    """LeRobot main's resolver: per-modality observation indices, falling back to the shared ones."""
    image_indices = getattr(cfg, "image_observation_delta_indices", None)
    state_indices = getattr(cfg, "state_observation_delta_indices", None)
    image_indices = cfg.observation_delta_indices if image_indices is None else image_indices
    state_indices = cfg.observation_delta_indices if state_indices is None else state_indices

    delta_timestamps = {}
    for key in ds_meta.features:
        policy_key = (rename_map or {}).get(key, key)
        if policy_key == REWARD and cfg.reward_delta_indices is not None:
            delta_timestamps[key] = [i / ds_meta.fps for i in cfg.reward_delta_indices]
        if policy_key == ACTION and cfg.action_delta_indices is not None:
            delta_timestamps[key] = [i / ds_meta.fps for i in cfg.action_delta_indices]
        if policy_key.startswith(OBS_IMAGE):
            indices = image_indices
        elif policy_key == OBS_STATE:
            indices = state_indices
        else:
            indices = cfg.observation_delta_indices if policy_key.startswith(OBS_PREFIX) else None
        if indices is not None:
            delta_timestamps[key] = [i / ds_meta.fps for i in indices]
    return delta_timestamps or None


def in_series(version: str, series: tuple[str, ...]) -> bool:
    """Whether `version` belongs to one of the release series ("0.6") in `series`."""
    return ".".join(map(str, Version(version).release[:2])) in series


def needs_patch(version: str) -> bool:
    return in_series(version, PATCHED_VERSIONS)


def install(version: str | None = None) -> bool:
    """Install the per-modality resolver into LeRobot if its version needs it; True if active."""
    import lerobot
    import lerobot.datasets
    import lerobot.datasets.factory as factory

    if not needs_patch(version or lerobot.__version__):
        return False
    if getattr(factory.resolve_delta_timestamps, _MARK, False):
        return True

    @functools.wraps(resolve_delta_timestamps)
    def patched(cfg, ds_meta, rename_map=None):
        return resolve_delta_timestamps(cfg, ds_meta, rename_map)

    setattr(patched, _MARK, True)
    patched.original = factory.resolve_delta_timestamps
    factory.resolve_delta_timestamps = patched
    lerobot.datasets.resolve_delta_timestamps = patched
    logging.debug("lerobot_policy_viper: per-modality delta indices installed for LeRobot %s", lerobot.__version__)
    return True


def lerobot_resolver():
    """LeRobot's own `resolve_delta_timestamps`, whether or not the patch is installed."""
    import lerobot.datasets.factory as factory

    return getattr(factory.resolve_delta_timestamps, "original", factory.resolve_delta_timestamps)


ASYNC_PATCHED_VERSIONS = ("0.6",)  # release series whose policy server accepts a fixed list of policy types


def register_async_policy(version: str | None = None) -> bool:
    """Add "viper" to the async policy server's `SUPPORTED_POLICIES` for LeRobot versions whose
    server accepts only a fixed list (0.6.x); True if "viper" is accepted afterwards. Needs
    `lerobot[async]` (grpcio)."""
    import lerobot

    if not in_series(version or lerobot.__version__, ASYNC_PATCHED_VERSIONS):
        return False
    from lerobot.async_inference import constants

    if "viper" not in constants.SUPPORTED_POLICIES:
        constants.SUPPORTED_POLICIES.append("viper")  # the server module holds this same list object
    return True


TORCHCODEC_FALLBACK = "'torchcodec' is installed but cannot be loaded"  # LeRobot 0.6's warning, with the load error
TORCHCODEC_ONE_LINE = ("torchcodec cannot be loaded here (no FFmpeg libraries it supports); LeRobot decodes videos "
                       "with PyAV instead. scripts/install_ffmpeg.sh installs FFmpeg for the faster torchcodec.")


class OneLineTorchcodecFallback(logging.Filter):
    """LeRobot logs torchcodec's whole load error (one traceback-like page per FFmpeg version it
    tried) every time it picks a video backend, although decoding then works through PyAV. This
    filter turns that warning into one line, once per process, and drops its repeats."""

    def __init__(self):
        super().__init__()
        self.said = False

    def filter(self, record: logging.LogRecord) -> bool:
        if TORCHCODEC_FALLBACK not in str(record.msg):
            return True
        if self.said:
            return False
        self.said = True
        record.msg, record.args = TORCHCODEC_ONE_LINE, ()
        return True


def quiet_torchcodec_fallback() -> None:
    """Install `OneLineTorchcodecFallback` on the logger of LeRobot's backend choice (once)."""
    logger = logging.getLogger("lerobot.utils.import_utils")
    if not any(isinstance(f, OneLineTorchcodecFallback) for f in logger.filters):
        logger.addFilter(OneLineTorchcodecFallback())
