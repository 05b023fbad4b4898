"""Forward-kinematics speed: our batched FK against pytorch-kinematics on the same URDF.

    python benchmarks/fk.py [--batch 10] [--repeats 300]

Batch 10 is the optimiser's (10 initial grasps, paper Sec. IV). Each timing is the median
over `--repeats` calls after a warm-up, in milliseconds, float32 on the CPU:
- `*_fwd_ms`: joints (B, 15) -> all link poses (B, L, 4, 4);
- `*_fwd_bwd_ms`: the same plus backward of a scalar of every pose;
- `points_fwd_bwd_ms`: joints + palm pose -> the 512 surface points, forward + backward
  (what one optimiser iteration needs from the hand).
The last line is `name=value` pairs.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from lensdff.shared.hand.kinematics import HandKinematics, PkHandKinematics
from lensdff.shared.hand.model import HandModel
from lensdff.shared.hand.params import JOINT_LOWER_RAD, JOINT_UPPER_RAD


def median_ms(step: Callable[[], None], repeats: int, warmup: int = 20) -> float:
    for _ in range(warmup):
        step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=300)
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    joints_np = rng.uniform(JOINT_LOWER_RAD, JOINT_UPPER_RAD, size=(args.batch, 15))
    joints = torch.tensor(joints_np, dtype=torch.float32)
    ours, pk = HandKinematics(torch.float32), PkHandKinematics(torch.float32)

    def forward(fk: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], None]:
        def step() -> None:
            with torch.no_grad():
                fk(joints)

        return step

    def forward_backward(fk: Callable[[torch.Tensor], torch.Tensor]) -> Callable[[], None]:
        def step() -> None:
            leaf = joints.clone().requires_grad_(True)
            fk(leaf).sum().backward()

        return step

    model = HandModel()
    T_world_palm = torch.eye(4).expand(args.batch, 4, 4).clone()

    def points_step() -> None:
        leaf = joints.clone().requires_grad_(True)
        pose = T_world_palm.clone().requires_grad_(True)
        model.surface_points_world(leaf, pose).sum().backward()

    results = {
        "fk_fwd_ms": median_ms(forward(ours), args.repeats),
        "fk_fwd_bwd_ms": median_ms(forward_backward(ours), args.repeats),
        "pk_fwd_ms": median_ms(forward(pk), args.repeats),
        "pk_fwd_bwd_ms": median_ms(forward_backward(pk), args.repeats),
        "points_fwd_bwd_ms": median_ms(points_step, args.repeats),
    }
    print(
        f"batch {args.batch}, float32, {torch.get_num_threads()} torch threads, "
        f"median of {args.repeats}"
    )
    print(
        f"ours:               forward {results['fk_fwd_ms']:.3f} ms, "
        f"forward+backward {results['fk_fwd_bwd_ms']:.3f} ms"
    )
    print(
        f"pytorch-kinematics: forward {results['pk_fwd_ms']:.3f} ms, "
        f"forward+backward {results['pk_fwd_bwd_ms']:.3f} ms"
    )
    print(f"512 surface points (ours), forward+backward {results['points_fwd_bwd_ms']:.3f} ms")
    print(" ".join(f"{name}={value:.4f}" for name, value in results.items()))


if __name__ == "__main__":
    main()
