"""Grasp trials per second with 1 and 2 worker processes: 120 grasps over 4 scenes.

The grasps are side approaches at each scene's 3 objects (palm toward the object's centre
from 10 directions, fingers closing as a cylindrical wrap), so some hold and many drop,
as in a real evaluation. Each worker count evaluates the same 120 grasps.

    python benchmarks/evaluator.py
"""

from __future__ import annotations

import time

import numpy as np
from lensdff.evaluator.config import EvaluatorSettings
from lensdff.evaluator.service import EvaluatorService
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.messages import EvaluateRequest, Grasp, Scene
from lensdff.shared.sim.scene import make_scene
from tqdm import tqdm

SCENE_SEEDS = (101, 102, 103, 104)
APPROACHES_PER_OBJECT = 10


def side_wraps(scene: Scene, name: str, count: int, rng: np.random.Generator) -> list[Grasp]:
    T_world_object = next(o.T_world_object for o in scene.objects if o.name == name)
    centre = T_world_object[:3, 3] + np.array([0.0, 0.0, 0.05])
    target = np.zeros(15)
    target[0:3] = 0.25, 1.4, 1.1
    for finger in range(1, 5):
        target[3 * finger + 1 : 3 * finger + 3] = 1.3, 1.0
    grasps = []
    for k in range(count):
        yaw = 2 * np.pi * k / count + rng.normal(0, 0.1)
        x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        y = np.array([0.0, 0.0, -1.0])
        z = np.cross(x, y)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], axis=1)
        T[:3, 3] = centre - (0.045 + rng.uniform(0, 0.02)) * x - 0.055 * z
        grasps.append(
            Grasp(
                primitive="cylindrical",
                T_world_palm=T,
                joints_pre_rad=np.zeros(15),
                joints_target_rad=target,
            )
        )
    return grasps


def main() -> None:
    rng = np.random.default_rng(0)
    requests = []
    for seed in tqdm(SCENE_SEEDS, desc="making scenes"):
        scene = make_scene(seed, None, n_objects=3)
        for item in scene.objects:
            requests.append(
                EvaluateRequest(
                    scene=scene,
                    target=item.name,
                    grasps=side_wraps(scene, item.name, APPROACHES_PER_OBJECT, rng),
                )
            )
    total = sum(len(r.grasps) for r in requests)
    rates = {}
    held = {}
    for workers in (1, 2):
        service = EvaluatorService(RuntimeSettings(), EvaluatorSettings(workers=workers))
        try:
            service.evaluate(
                requests[0].model_copy(update={"grasps": requests[0].grasps[:workers]})
            )
            started = time.perf_counter()
            results = []
            for request in tqdm(requests, desc=f"{workers} worker(s)"):
                results.extend(service.evaluate(request).results)
            elapsed = time.perf_counter() - started
        finally:
            service.close()
        rates[workers] = total / elapsed
        held[workers] = sum(r.held_over_s["3"] for r in results)
        print(
            f"{workers} worker(s): {total} trials in {elapsed:.1f} s = {rates[workers]:.1f} "
            f"trials/s; held 3 s: {held[workers]}/{total}"
        )
    assert held[1] == held[2], "results must not depend on the worker count"
    print(f"grasps={total} held3s={held[1]}")
    print(f"trials_per_s_1worker={rates[1]:.2f} trials_per_s_2workers={rates[2]:.2f}")


if __name__ == "__main__":
    main()
