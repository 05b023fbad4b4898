"""Training data: rendered views of training scenes, cut into crops exactly as inference cuts
them (`lensdff.perception.features.padded_box`, then the embedded backend's
`square_crop_region` + `crop_to_input`), with each object's and part's pooling weights."""

from __future__ import annotations

import multiprocessing
from typing import Any

import numpy as np
import torch
from lensdff.perception.embedded import (
    EncoderArchitecture,
    crop_to_input,
    mask_to_grid,
    square_crop_region,
)
from lensdff.perception.features import mask_box, padded_box
from lensdff.perception.training.captions import CaptionBank
from lensdff.perception.training.tunables import TRAINING_SEED_MIN, TrainingConfig
from lensdff.shared.messages import Scene
from lensdff.shared.sim import (
    SceneError,
    build_world,
    default_library,
    demo_views,
    direct_client,
    make_scene,
    orbit_view,
    render_ground_truth_mask,
    render_observation,
    test_views,
)
from lensdff.shared.sim.objects.colours import PALETTE
from tqdm import tqdm


def _target_centre_world(scene: Any, name: str) -> np.ndarray:
    library = default_library()
    item = next(o for o in scene.objects if o.name == name)
    model = library.build(item.category, item.seed)
    return (item.T_world_object @ np.append(model.bounds_m.mean(axis=0), 1.0))[:3]


def _scene_samples(job: tuple[int, TrainingConfig, int, int]) -> dict[str, np.ndarray]:
    """Render one training scene's views and cut its crops (runs in a worker process).

    Returns arrays over the scene's crops: `crops (n, S, S, 3) uint8`, `object_weights
    (n, g, g) float16`, `part_weights (n, P, g, g) float16`, `part_key (n, P) int16`,
    `category (n,)`, `colour (n,)`, `view (n,)` (view number within the scene).
    """
    torch.set_num_threads(1)
    scene_seed, config, max_parts, input_px = job
    architecture = EncoderArchitecture(input_px=input_px)
    library = default_library()
    categories = library.names(split="train")  # the caption bank's categories
    colours = list(PALETTE)
    rng = np.random.default_rng(scene_seed)
    out: dict[str, list[Any]] = {k: [] for k in ("crops", "ow", "pw", "pk", "cat", "col", "view")}
    scene: Scene | None
    try:
        scene = make_scene(scene_seed, n_objects=3)
    except SceneError:  # these three do not fit on the table: no crops from this seed
        scene = None
    with direct_client() as client_id:
        poses: list[np.ndarray] = []
        if scene is not None:
            build_world(scene, client_id)
        for v in range(config.views_per_scene if scene is not None else 0):
            assert scene is not None
            target = scene.objects[int(rng.integers(len(scene.objects)))].name
            if v == 0:
                poses.append(test_views(scene, target)[int(rng.integers(3))])
            elif v == 1:
                poses.append(demo_views(scene, target)[int(rng.integers(4))])
            else:
                centre = _target_centre_world(scene, target)
                reference = test_views(scene, target)[0]
                distance = float(np.linalg.norm(reference[:3, 3] - centre))
                poses.append(
                    orbit_view(
                        centre,
                        distance * rng.uniform(*config.orbit_distance_scale),
                        rng.uniform(0.0, 360.0),
                        rng.uniform(*config.orbit_elevation_deg),
                    )
                )
        for v, T_world_camera in enumerate(poses):
            rgb = render_observation(client_id, T_world_camera).rgb
            truth = render_ground_truth_mask(client_id, T_world_camera)
            assert scene is not None
            for item in scene.objects:
                mask = truth.mask(item.name)
                if mask.sum() < config.min_object_px:
                    continue
                model = library.build(item.category, item.seed)
                box = mask_box(mask)
                for _ in range(config.paddings_per_object):
                    fraction = rng.uniform(*config.padding_range)
                    min_pad_px = int(
                        rng.integers(config.min_pad_px_range[0], config.min_pad_px_range[1] + 1)
                    )
                    height, width = rgb.shape[:2]
                    region = square_crop_region(
                        padded_box(box, height, width, fraction, min_pad_px)
                    )
                    part_weights = np.zeros((max_parts, architecture.grid_px, architecture.grid_px))
                    part_key = np.full(max_parts, -1, dtype=np.int16)
                    for p, part in enumerate(model.part_names[:max_parts]):
                        part_weights[p] = mask_to_grid(
                            truth.mask(item.name, part), region, architecture.grid_px
                        )
                        part_key[p] = p  # part order of the model; mapped to keys by caller
                    out["crops"].append(crop_to_input(rgb, region, input_px))
                    out["ow"].append(mask_to_grid(mask, region, architecture.grid_px))
                    out["pw"].append(part_weights)
                    out["pk"].append(part_key)
                    out["cat"].append(categories.index(item.category))
                    out["col"].append(colours.index(model.colour_word))
                    out["view"].append(v)
    n = len(out["crops"])
    g = architecture.grid_px
    return {
        "crops": np.stack(out["crops"]) if n else np.zeros((0, input_px, input_px, 3), np.uint8),
        "object_weights": np.asarray(out["ow"], dtype=np.float16).reshape(n, g, g),
        "part_weights": np.asarray(out["pw"], dtype=np.float16).reshape(n, max_parts, g, g),
        "part_index": np.asarray(out["pk"], dtype=np.int16).reshape(n, max_parts),
        "category": np.asarray(out["cat"], dtype=np.int16),
        "colour": np.asarray(out["col"], dtype=np.int16),
        "view": np.asarray(out["view"], dtype=np.int32),
    }


def generate_training_data(
    seed: int, config: TrainingConfig, bank: CaptionBank, architecture: EncoderArchitecture
) -> dict[str, np.ndarray]:
    """Render `config.n_scenes` training scenes in `config.workers` processes; all crops.

    Scene k has seed `TRAINING_SEED_MIN + seed * 10_000 + k`, so different training seeds
    draw different scenes and none is below `TRAINING_SEED_MIN`.
    """
    max_parts = max(
        len(default_library().build(c, 0).part_names)
        for c in default_library().names(split="train")
    )
    seeds = [TRAINING_SEED_MIN + seed * 10_000 + k for k in range(config.n_scenes)]
    jobs = [(s, config, max_parts, architecture.input_px) for s in seeds]
    if config.workers > 1:
        context = multiprocessing.get_context("spawn")
        with context.Pool(config.workers) as pool:
            results = list(
                tqdm(
                    pool.imap(_scene_samples, jobs, chunksize=2),
                    total=len(jobs),
                    desc="rendering training scenes",
                )
            )
    else:
        results = [_scene_samples(job) for job in tqdm(jobs, desc="rendering training scenes")]
    data = {k: np.concatenate([r[k] for r in results]) for k in results[0]}
    # global view ids, and part indices -> part-caption keys of the bank
    data["view"] = np.concatenate(
        [r["view"] + i * config.views_per_scene for i, r in enumerate(results)]
    )
    key_of = {key: i for i, key in enumerate(bank.part_keys)}
    library = default_library()
    part_key = np.full(data["part_index"].shape, -1, dtype=np.int64)
    for c, category in enumerate(bank.categories):
        parts = library.build(category, 0).part_names
        rows = data["category"] == c
        for p, part in enumerate(parts[:max_parts]):
            part_key[rows, p] = key_of[(category, part)]
    data["part_key"] = part_key
    return data
