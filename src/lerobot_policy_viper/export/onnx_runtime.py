"""ONNX Runtime in place of `ViperModel` at inference: the same two calls the policy makes
(`frame_features` when it observes a camera frame, a call with the histories when it plans), on the
graphs of an exported folder."""

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..configuration_viper import ViperConfig

ENCODER_FILE, PLANNER_FILE = "encoder.onnx", "planner.onnx"
INSTALL_HINT = 'pip install "lerobot_policy_viper[export]"'


def import_onnxruntime():
    try:
        import onnxruntime
    except ImportError as err:
        raise ImportError(f"`runtime='onnx'` needs ONNX Runtime: {INSTALL_HINT}") from err
    return onnxruntime


def graph_files(config: ViperConfig) -> list[str]:
    return [ENCODER_FILE, PLANNER_FILE] if config.uses_images else [PLANNER_FILE]


def _numpy(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().to("cpu", torch.float32).numpy())


class OnnxViperModel:
    """The exported graphs of one checkpoint behind `ViperModel`'s inference interface.

    Args:
        folder: a `viper-export` folder (`encoder.onnx` for camera inputs, `planner.onnx`).
        config: the policy's config (which cameras, in which order).
        threads: ONNX Runtime's intra-op threads (default: torch's thread count, as PyTorch uses).
    """

    def __init__(self, folder: Path, config: ViperConfig, threads: int | None = None):
        ort = import_onnxruntime()
        folder = Path(folder)
        missing = [name for name in graph_files(config) if not (folder / name).is_file()]
        if missing:
            raise FileNotFoundError(f"`runtime='onnx'` needs {missing} in {folder}: export the checkpoint first "
                                    f"(viper-export --checkpoint <pretrained_model> --out <dir>).")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # Two sessions (encoder, planner) run one after the other: threads spinning in one
        # session's pool after its run would take the cores the other one needs.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")

        def session(name):
            return ort.InferenceSession(str(folder / name), options, providers=["CPUExecutionProvider"])

        self.camera_keys = list(config.image_features) if config.uses_images else []
        self.encoder = session(ENCODER_FILE) if config.uses_images else None
        self.planner = session(PLANNER_FILE)
        self.plan_names = [o.name for o in self.planner.get_outputs()]
        self._planner_inputs = [i.name for i in self.planner.get_inputs()]

    def frame_features(self, frames: dict[str, Tensor]) -> dict[str, Tensor]:
        """{camera key: (B, 3, h, w) normalised frame} -> {camera key: (B, P_c, C) features}."""
        device = next(iter(frames.values())).device
        feeds = {key: _numpy(frames[key]) for key in self.camera_keys}
        return {key: torch.from_numpy(f).to(device)
                for key, f in zip(self.camera_keys, self.encoder.run(None, feeds), strict=True)}

    def __call__(self, state_history: Tensor, extero: Tensor) -> dict[str, Tensor]:
        """The plan's tensors, as `ViperModel.forward` returns them (see `PlannerGraph`)."""
        feeds = dict(zip(self._planner_inputs, (_numpy(state_history), _numpy(extero)), strict=True))
        outs = self.planner.run(None, feeds)
        return {name: torch.from_numpy(o).to(state_history.device) for name, o in zip(self.plan_names, outs, strict=True)}
