"""Forward-kinematics speed: our batched FK against pytorch-kinematics on the same URDF.

    python benchmarks/fk.py [--batch 10] [--repeats 300]

Batch 10 is the optimiser's (10 initial grasps, paper Sec. IV). Each timing is the median
over `--repeats` calls after a warm-up, in milliseconds, float32 on the CPU, one torch
thread by default (these tensors are too small for intra-op threads to help). The
variants run interleaved, one call of each per round, so that load from other processes
on the machine hits them all alike:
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


def median_ms(
    steps: dict[str, Callable[[], None]], repeats: int, warmup: int = 20
) -> dict[str, float]:
    """Median wall time of each step in ms, the steps interleaved round by round."""
    for _ in range(warmup):
        for step in steps.values():
            step()
    times: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(repeats):
        for name, step in steps.items():
            start = time.perf_counter()
            step()
            times[name].append(time.perf_counter() - start)
    return {name: 1e3 * statistics.median(values) for name, values in times.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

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

    steps = {
        "fk_fwd_ms": forward(ours),
        "fk_fwd_bwd_ms": forward_backward(ours),
        "pk_fwd_ms": forward(pk),
        "pk_fwd_bwd_ms": forward_backward(pk),
        "points_fwd_bwd_ms": points_step,
    }
    results = median_ms(steps, args.repeats)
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
