"""How fast this machine is right now: fixed workloads, timed before every cell.

The machine's CPU model changes between days (an Intel Xeon with AMX, an AMD EPYC with AVX2
only), and a CPU model moves different workloads by different factors: one ResNet-18 step
(`speed_probe`) can read the same on two machines where the benchmark's camera cells run at very
different speeds. So the probe times what the benchmarks spend their time on as well
(`step_probe`): one training step of the camera track's Viper and of its ACT, at the track's
frame size, built in memory from the same presets the benchmark trains (no dataset, no
download). Every cell records these figures and `machine.machine_info()` beside its s/step.
"""

import json
import statistics
import time

import torch
from torchvision.models import resnet18

PROBE_BATCH, PROBE_IMAGE = 8, (96, 128)  # the camera track's frame size
STEP_REPEATS = 5  # timed training steps per policy (after one warm-up step)


def _median_s(step, repeats: int) -> float:
    """Median seconds of `step()` over `repeats` calls after one warm-up call."""
    times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return round(statistics.median(times[1:]), 4)


def speed_probe(repeats: int = 5) -> float:
    """Median seconds of one ResNet-18 training step (forward, backward, SGD) on a batch of 8
    random 96x128 frames, on the CPU with torch's default threads, after one warm-up step."""
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = resnet18(weights=None)
        frames = torch.randn(PROBE_BATCH, 3, *PROBE_IMAGE)
        labels = torch.randint(0, 1000, (PROBE_BATCH,))
    optimizer = torch.optim.SGD(model.parameters(), lr=1e-3)

    def step():
        loss = torch.nn.functional.cross_entropy(model(frames), labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return _median_s(step, repeats)


def _features(state_dim: int = 14):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

    inputs = {OBS_STATE: PolicyFeature(FeatureType.STATE, (state_dim,)),
              f"{OBS_IMAGES}.top": PolicyFeature(FeatureType.VISUAL, (3, *PROBE_IMAGE))}
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (state_dim,))}


def _flag_values(flags: tuple[str, ...]) -> dict:
    """`--policy.name=value` flags as {name: value} (JSON values where they parse, else strings)."""
    out = {}
    for flag in flags:
        name, sep, value = flag.removeprefix("--policy.").partition("=")
        if sep and flag.startswith("--policy.") and name not in ("type", "device", "push_to_hub"):
            try:
                out[name] = json.loads(value)
            except json.JSONDecodeError:
                out[name] = None if value == "null" else value
    return out


def viper_camera_policy():
    """The camera track's Viper (configs/viper_cpu_pixels.json) on a 96x128 top camera + 14 joints."""
    from ..configuration_viper import ViperConfig
    from ..modeling_viper import ViperPolicy
    from .grid import CONFIGS

    fields = {k: v for k, v in json.loads((CONFIGS / "viper_cpu_pixels.json").read_text())["policy"].items()
              if k not in ("type", "device", "push_to_hub")}
    inputs, outputs = _features()
    return ViperPolicy(ViperConfig(input_features=inputs, output_features=outputs, device="cpu", **fields))


def act_camera_policy():
    """The camera track's ACT (the benchmark's flags in `grid._ACT`) on the same inputs."""
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.act.modeling_act import ACTPolicy

    from .grid import _ACT

    inputs, outputs = _features()
    fields = _flag_values(_ACT)
    return ACTPolicy(ACTConfig(input_features=inputs, output_features=outputs, device="cpu", **fields))


def random_batch(policy, batch_size: int) -> dict[str, torch.Tensor]:
    """A normalised training batch with the policy's data windows (random values)."""
    from lerobot.utils.constants import ACTION, OBS_STATE

    cfg = policy.config
    g = torch.Generator().manual_seed(0)
    s, a = cfg.robot_state_feature.shape[0], cfg.action_feature.shape[0]
    horizon = len(cfg.action_delta_indices)
    state_t = len(cfg.state_observation_delta_indices) if cfg.type == "viper" else None
    image_t = len(cfg.extero_delta_indices) if cfg.type == "viper" else None

    def window(t, *shape):
        return torch.randn(batch_size, *((t,) if t else ()), *shape, generator=g)

    batch = {OBS_STATE: window(state_t, s), ACTION: window(horizon, a),
             f"{ACTION}_is_pad": torch.zeros(batch_size, horizon, dtype=torch.bool)}
    if state_t:
        batch[f"{OBS_STATE}_is_pad"] = torch.zeros(batch_size, state_t, dtype=torch.bool)
    for key, ft in cfg.image_features.items():
        batch[key] = window(image_t, *ft.shape)
        if image_t:
            batch[f"{key}_is_pad"] = torch.zeros(batch_size, image_t, dtype=torch.bool)
    return batch


def training_step_s(policy, batch_size: int = PROBE_BATCH, repeats: int = STEP_REPEATS) -> float:
    """Median seconds of one training step (forward, backward, AdamW) of `policy` in train mode."""
    with torch.random.fork_rng():
        torch.manual_seed(0)
        batch = random_batch(policy, batch_size)
    policy.train()
    optimizer = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)

    def step():
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    return _median_s(step, repeats)


def step_probe() -> dict[str, float]:
    """The probes: {"resnet18_s": `speed_probe()`, "viper_camera_step_s", "act_camera_step_s"}
    (one training step each at batch 8, 96x128 frames; the policies' ratio is what a CPU model
    changes and a ResNet-18 step alone does not show)."""
    with torch.random.fork_rng():
        torch.manual_seed(0)
        viper, act = viper_camera_policy(), act_camera_policy()
    return {"resnet18_s": speed_probe(), "viper_camera_step_s": training_step_s(viper),
            "act_camera_step_s": training_step_s(act)}
