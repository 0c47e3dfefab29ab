"""The two inference graphs of a `ViperModel`, as modules whose positional inputs and tuple outputs
are what `torch.onnx.export` traces."""

from torch import Tensor, nn

from ..modeling_viper import ViperModel


def plan_outputs(model: ViperModel) -> list[str]:
    """Names of a plan's tensors, the keys of `ViperModel.forward`'s dict, in the graph's order."""
    names = ["action"]
    if model.state_head is not None:
        names.append("state")
    if model.extero_head is not None:
        names.append("extero")
    return names


class EncoderGraph(nn.Module):
    """One observation's camera frames -> their features, camera by camera.

    forward(*frames): frames[c] (B, 3, h_c, w_c) normalised images of camera c (the order of
    `config.image_features`) -> tuple of (B, P_c, C) grid features (`ViperModel.frame_features`).
    """

    def __init__(self, model: ViperModel):
        super().__init__()
        self.model = model

    def forward(self, *frames: Tensor) -> tuple[Tensor, ...]:
        return tuple(self.model.frame_features(f) for f in frames)


class PlannerGraph(nn.Module):
    """One plan from the histories.

    forward(state_history (B, H, S), extero (B, F, P, C) camera features or (B, F, E) environment
    states) -> ("action" (B, N, A), "state" (B, N, S), "extero" (B, M, P, C) or (B, M, E)), the
    last two where the model predicts them (`plan_outputs`).
    """

    def __init__(self, model: ViperModel):
        super().__init__()
        self.model = model
        self.outputs = plan_outputs(model)

    def forward(self, state_history: Tensor, extero: Tensor) -> tuple[Tensor, ...]:
        plan = self.model(state_history, extero)
        return tuple(plan[name] for name in self.outputs)
