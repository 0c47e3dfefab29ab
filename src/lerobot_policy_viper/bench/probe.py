"""How fast this machine is right now: a fixed workload, timed before every cell.

This machine's speed varies between days (the same camera training step took 2.6 s on one day
and 6.3 s on another, with nothing else running), so a wall-clock budget buys different numbers
of steps on different days. Every cell records this figure beside its s/step, and
`viper-bench probe` prints it before a cell is started, so a slow day can be told from a slow
policy.
"""

import statistics
import time

import torch
from torchvision.models import resnet18

PROBE_BATCH, PROBE_IMAGE = 8, (96, 128)  # the camera track's frame size


def speed_probe(repeats: int = 5) -> float:
    """Median seconds of one ResNet-18 training step (forward, backward, SGD) on a batch of 8
    random 96x128 frames, on the CPU with torch's default threads, after one warm-up step."""
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model = resnet18(weights=None)
        frames = torch.randn(PROBE_BATCH, 3, *PROBE_IMAGE)
        labels = torch.randint(0, 1000, (PROBE_BATCH,))
    optimizer = torch.optim.SGD(model.parameters(), lr=1e-3)
    times = []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        loss = torch.nn.functional.cross_entropy(model(frames), labels)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        times.append(time.perf_counter() - start)
    return round(statistics.median(times[1:]), 4)
