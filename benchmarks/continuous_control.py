"""Step latency of the AIC and the u-AIC (one arm and 1000 arms batched) against the 1 kHz real-time loop.

Usage: ``python benchmarks/continuous_control.py [--steps N] [--threads T]``. Prints a table: microseconds per
control step (median of repeated blocks), arms per second, and the margin over the 1 ms budget of a 1 kHz loop.
Targets from the issue: one u-AIC step < 100 us, 1000 arms batched < 1 ms per step.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from aiflow.continuous import AIC, UAIC


def _readings(batch: int, dtype: torch.dtype, generator: torch.Generator) -> dict[str, torch.Tensor]:
    q = torch.tensor([-math.pi / 2, 0.0], dtype=dtype) + 1e-3 * torch.randn(batch, 2, dtype=dtype, generator=generator)
    return {"q": q, "qd": 1e-3 * torch.randn(batch, 2, dtype=dtype, generator=generator)}


def measure(name: str, batch: int, gradient: str, dtype: torch.dtype, steps: int, blocks: int = 5) -> float:
    """Median microseconds per ``step`` over ``blocks`` blocks of ``steps`` steps (readings pre-generated)."""
    controller = AIC(gradient=gradient) if name == "AIC" else UAIC(gradient=gradient)
    start = torch.tensor([[-math.pi / 2, 0.0]], dtype=dtype).expand(batch, 2).clone()
    controller.reset(start)
    generator = torch.Generator().manual_seed(0)
    readings = [_readings(batch, dtype, generator) for _ in range(64)]
    goal = torch.tensor([-0.2, 0.3], dtype=dtype)
    timings = []
    with torch.no_grad():
        for _ in range(20):
            controller.step(readings[0], goal)
        for _ in range(blocks):
            begin = time.perf_counter()
            for k in range(steps):
                controller.step(readings[k % 64], goal)
            timings.append((time.perf_counter() - begin) / steps * 1e6)
    return statistics.median(timings)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for name in ("AIC", "UAIC"):
        for gradient in ("closed_form", "autograd"):
            for dtype in (torch.float64, torch.float32):
                for batch in (1, 1000):
                    us = measure(name, batch, gradient, dtype, args.steps)
                    rows.append((name, gradient, str(dtype).replace("torch.", ""), batch, us))
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.steps} steps x 5 blocks (median)")
    header = (
        f"{'controller':<10} {'gradient':<12} {'dtype':<8} {'arms':>5} {'us/step':>9} {'arm-steps/s':>12} "
        f"{'x real time':>11}"
    )
    print(header)
    print("-" * len(header))
    for name, gradient, dtype, batch, us in rows:
        print(
            f"{name:<10} {gradient:<12} {dtype:<8} {batch:>5} {us:>9.1f} {batch / us * 1e6:>12.3g} {1000.0 / us:>11.1f}"
        )


if __name__ == "__main__":
    main()
