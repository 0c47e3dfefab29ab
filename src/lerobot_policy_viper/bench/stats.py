"""Success-rate statistics of the benchmark."""

import math


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (95% for z = 1.96) of a success rate k/n, in percent."""
    if n <= 0:
        raise ValueError(f"Need at least one episode, got n={n}.")
    if not 0 <= k <= n:
        raise ValueError(f"Successes must be in 0..{n}, got {k}.")
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (round(100 * max(0.0, centre - half), 1), round(100 * min(1.0, centre + half), 1))


def overlap(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Two intervals overlap: a difference between them is reported as no measurable effect."""
    return a[0] <= b[1] and b[0] <= a[1]
