"""Train the embedded backend's crop encoder: render data, contrastive training, held-out metrics.

`lensdff train-vision` (`train_vision_main`) reproduces the shipped weights from a seed:

1. **Data.** Table scenes of 3 library objects (`make_scene`, scene seeds `TRAINING_SEED_MIN +
   10_000 * seed + k`) seen from the protocol's wrist views (`test_views`), the demo views
   (`demo_views`) and random orbits around a target, rendered at the full 640x480. For every
   visible object the ground-truth mask's box is padded (random paddings around the segmenter's
   default, 10 % or at least 8 px) and cut exactly like `EmbeddedBackend.encode_crop` does
   (`square_crop_region` + `crop_to_input`), so the network trains on what inference feeds it:
   objects in clutter with neighbours partly inside the box. Per crop we keep the object's and each
   part's pooling weights on the feature grid (`mask_to_grid`).
2. **Captions.** Object captions from category names (and the aliases no held-out
   paraphrase uses), colour words and many templates; part captions from the library's
   part names. All embedded once by the frozen all-MiniLM-L6-v2 (unit norm).
3. **Loss** (InfoNCE, temperature `TrainingConfig.temperature`): mask-pooled object
   features vs the whole object-caption bank (image -> text, every matching caption a
   positive); a caption vs the batch's objects (text -> image: what target selection does,
   and a batch holds whole views, so the competitors include the same view's neighbours);
   per-part mean pixel similarity: a part caption vs the object's parts (text -> region),
   and pooled part features vs the part-caption bank.
4. **Held-out metrics** on scenes with seeds below `TRAINING_SEED_MIN`, rendered at 640x480
   from the first wrist view of each target: target selection by mask-pooled crop
   features for category prompts and for `HELD_OUT_PARAPHRASES` (never in training), and
   the handle-vs-other-part check on held-out mugs and hammers.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from lensdff.perception.embedded import (
    DEFAULT_WEIGHTS_PATH,
    CropEncoder,
    EmbeddedBackend,
    EncoderArchitecture,
    crop_to_input,
    embed_texts,
    images_to_input,
    load_text_model,
    mask_to_grid,
    save_weights,
    square_crop_region,
)
from lensdff.shared.errors import BadRequestError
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
from lensdff.shared.sim.objects import normalise_name
from lensdff.shared.sim.objects.colours import PALETTE
from lensdff.shared.sim.objects.model import article
from tqdm import tqdm

log = logging.getLogger(__name__)

# Scene seeds at or above this are training data; held-out metrics and benchmarks use seeds
# below it, so no benchmark scene was ever seen in training.
TRAINING_SEED_MIN = 100_000
CAPTION_VERSION = "captions-v1"

# Caption templates used in training. {article} goes with the word after it.
OBJECT_TEMPLATES_COLOURED: tuple[str, ...] = (
    "{article} {colour} {name}",
    "the {colour} {name}",
    "a photo of {article} {colour} {name}",
    "the {name} that is {colour}",
    "{colour} {name}",
)
OBJECT_TEMPLATES_PLAIN: tuple[str, ...] = (
    "the {name}",
    "{name_article} {name}",
    "{name}",
    "a photo of {name_article} {name}",
    "the {name} on the table",
)
PART_TEMPLATES: tuple[str, ...] = (
    "the {part} of {name_article} {name}",
    "the {part} of the {name}",
    "the {name}'s {part}",
)

# Prompts that never appear in training (nor do the aliases they share a word with): the
# paraphrase metric. {colour} is the target's colour word.
HELD_OUT_PARAPHRASES: dict[str, tuple[str, ...]] = {
    "mug": ("a coffee cup", "a cup for tea"),
    "soup can": ("a can of soup", "a tin of soup"),
    "mustard bottle": ("the {colour} bottle", "a bottle of mustard"),
    "water bottle": ("a bottle of water",),
    "hammer": ("a tool for hitting nails",),
    "screwdriver": ("a tool for turning screws",),
    "drill": ("a power tool",),
    "frying pan": ("a cooking pan",),
    "pitcher": ("a jug for water",),
    "bowl": ("a dish for soup",),
    "banana": ("a long curved fruit",),
    "teddy bear": ("a stuffed toy",),
    "cracker box": ("a box of biscuits",),
    "sugar box": ("a pack of sugar",),
}
STOPWORDS = frozenset({"a", "an", "the", "of", "for", "to", "with", "on", "that", "is"})


@dataclass(frozen=True)
class TrainingConfig:
    """Every tunable of data generation, training and the held-out evaluation."""

    n_scenes: int = 330  # training scenes, seeds TRAINING_SEED_MIN + seed * 10_000 + k
    views_per_scene: int = 4  # 1 wrist view, 1 demo view, 2 random orbits of a target
    paddings_per_object: int = 2  # crops per visible object, each with its own padding
    # Crop padding on each side: max(a fraction of the box's larger side, some pixels), drawn
    # around the segmenter's default (10 %, at least 8 px) so any nearby setting is in range.
    padding_range: tuple[float, float] = (0.04, 0.30)
    min_pad_px_range: tuple[int, int] = (3, 14)
    min_object_px: int = 60  # an object needs this many visible pixels (640x480) to count
    min_part_cells: float = 1.0  # a part needs this much grid-cell area to be pooled
    orbit_elevation_deg: tuple[float, float] = (30.0, 80.0)
    orbit_distance_scale: tuple[float, float] = (0.85, 1.4)
    workers: int = 2
    epochs: int = 8
    batch_views: int = 32  # a batch holds whole views (about 3 objects each)
    learning_rate: float = 3e-3
    weight_decay: float = 1e-4
    temperature: float = 0.05  # InfoNCE, as in the design notes' reference model
    part_loss_weight: float = 1.0
    minutes: float = 22.0  # wall-clock budget for data + training (evaluation not counted)
    eval_scenes: int = 40  # held-out 3-object scenes, seeds 1..eval_scenes
    eval_part_objects: int = 20  # held-out mugs and as many hammers, seeds 50_001..
    eval_part_seed0: int = 50_001
    eval_padding_fraction: float = 0.10  # the segmenter's default crop padding
    eval_min_pad_px: int = 8


TRAINING = TrainingConfig()
PART_CHECK_CATEGORIES = {"mug": "body", "hammer": "head"}  # handle vs this part


# ---- captions ------------------------------------------------------------------------------
@dataclass
class CaptionBank:
    """Caption texts with what they describe, and their frozen MiniLM embeddings.

    Object captions: `object_category[j]` (index into `categories`), `object_colour[j]`
    (index into `colours`, -1 when the caption names no colour). Part captions:
    `part_key[j]` indexes `part_keys` ((category, part) pairs).
    """

    categories: list[str]
    colours: list[str]
    part_keys: list[tuple[str, str]]
    object_texts: list[str] = field(default_factory=list)
    object_category: list[int] = field(default_factory=list)
    object_colour: list[int] = field(default_factory=list)
    part_texts: list[str] = field(default_factory=list)
    part_key: list[int] = field(default_factory=list)
    object_embeddings: np.ndarray | None = None  # (M, 384) float32
    part_embeddings: np.ndarray | None = None  # (Q, 384) float32


def _content_words(text: str) -> set[str]:
    return {w for w in re.findall(r"[a-z]+", text.lower()) if w not in STOPWORDS}


def training_aliases(category: str, aliases: Sequence[str]) -> list[str]:
    """Aliases usable in training: those sharing no word with a held-out paraphrase."""
    held = set().union(
        *(_content_words(p.replace("{colour}", "")) for p in HELD_OUT_PARAPHRASES.get(category, ()))
    )
    return [a for a in aliases if not (_content_words(a) & held)]


def held_out_prompts(category: str, colour: str) -> list[str]:
    """The held-out paraphrases for an object of `category` painted `colour`."""
    return [p.format(colour=colour) for p in HELD_OUT_PARAPHRASES.get(category, ())]


def build_caption_bank() -> CaptionBank:
    """All training captions of the default library (texts only; see `embed_caption_bank`)."""
    library = default_library()
    categories = library.names()
    colours = list(PALETTE)
    part_keys: list[tuple[str, str]] = []
    bank = CaptionBank(categories, colours, part_keys)
    for ci, category in enumerate(library):
        names = [category.name] + training_aliases(category.name, category.aliases)
        for name in names:
            for template in OBJECT_TEMPLATES_PLAIN:
                bank.object_texts.append(template.format(name=name, name_article=article(name)))
                bank.object_category.append(ci)
                bank.object_colour.append(-1)
        for colour in category.colours:
            for k, template in enumerate(OBJECT_TEMPLATES_COLOURED):
                name = names[k % len(names)]  # aliases in some coloured captions, not all
                bank.object_texts.append(
                    template.format(name=name, colour=colour, article=article(colour))
                )
                bank.object_category.append(ci)
                bank.object_colour.append(colours.index(colour))
        for part in library.build(category.name, 0).part_names:
            part_keys.append((category.name, part))
            for template in PART_TEMPLATES:
                bank.part_texts.append(
                    template.format(
                        part=part, name=category.name, name_article=article(category.name)
                    )
                )
                bank.part_key.append(len(part_keys) - 1)
    held = {
        normalise_name(p.format(colour=c))
        for cat, ps in HELD_OUT_PARAPHRASES.items()
        for p in ps
        for c in colours
    }
    leaked = [t for t in bank.object_texts + bank.part_texts if normalise_name(t) in held]
    if leaked:  # a held-out paraphrase must never be a training caption
        raise RuntimeError(f"held-out paraphrases in the training captions: {leaked}")
    return bank


def embed_caption_bank(bank: CaptionBank, text_model: Any) -> CaptionBank:
    bank.object_embeddings = embed_texts(text_model, bank.object_texts)
    bank.part_embeddings = embed_texts(text_model, bank.part_texts)
    return bank


# ---- data ----------------------------------------------------------------------------------
def _target_centre_world(scene: Any, name: str) -> np.ndarray:
    library = default_library()
    item = next(o for o in scene.objects if o.name == name)
    model = library.build(item.category, item.seed)
    return (item.T_world_object @ np.append(model.bounds_m.mean(axis=0), 1.0))[:3]


def _box_of(mask: np.ndarray) -> tuple[int, int, int, int]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def padded_box(
    box_xyxy: tuple[int, int, int, int], fraction: float, min_pad_px: int, shape: tuple[int, ...]
) -> tuple[int, int, int, int]:
    """The box grown on each side by max(`fraction` of its larger side, `min_pad_px`), clipped."""
    x0, y0, x1, y1 = box_xyxy
    pad = max(int(min_pad_px), int(round(fraction * max(x1 - x0, y1 - y0))))
    height, width = shape[:2]
    return max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, width), min(y1 + pad, height)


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
    categories = library.names()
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
                box = _box_of(mask)
                for _ in range(config.paddings_per_object):
                    fraction = rng.uniform(*config.padding_range)
                    min_pad_px = int(
                        rng.integers(config.min_pad_px_range[0], config.min_pad_px_range[1] + 1)
                    )
                    region = square_crop_region(padded_box(box, fraction, min_pad_px, rgb.shape))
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
        len(default_library().build(c, 0).part_names) for c in default_library().names()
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


# ---- training ------------------------------------------------------------------------------
def _multi_positive_nce(logits: torch.Tensor, positive: torch.Tensor) -> torch.Tensor:
    """Mean over rows of -log(sum of positive softmax mass); rows need >= 1 positive."""
    masked = logits.masked_fill(~positive, float("-inf"))
    return (torch.logsumexp(logits, dim=1) - torch.logsumexp(masked, dim=1)).mean()


def _pooled(features_unit: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Mean unit pixel feature under grid weights: `(B, D, g, g)`, `(B, K, g, g)` -> `(B, K, D)`."""
    total = weights.sum(dim=(2, 3)).clamp_min(1e-6)
    return torch.einsum("bdij,bkij->bkd", features_unit, weights) / total[..., None]


def _batch_loss(
    encoder: CropEncoder,
    batch: dict[str, torch.Tensor],
    tensors: dict[str, torch.Tensor],
    config: TrainingConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, dict[str, float]]:
    features = F.normalize(encoder(images_to_input(batch["crops"])), dim=1)  # (B, D, g, g)
    temperature = config.temperature
    # object features vs captions
    z = F.normalize(_pooled(features, batch["object_weights"][:, None])[:, 0], dim=1)  # (B, D)
    cap_cat, cap_col = tensors["object_category"], tensors["object_colour"]
    match = (batch["category"][:, None] == cap_cat[None]) & (
        (cap_col[None] < 0) | (batch["colour"][:, None] == cap_col[None])
    )  # (B, M)
    loss_image_text = _multi_positive_nce(z @ tensors["object_embeddings"].T / temperature, match)
    pick = torch.multinomial(match.float(), 1, generator=generator)[:, 0]  # a caption per crop
    text = tensors["object_embeddings"][pick]  # (B, D)
    loss_text_image = _multi_positive_nce(text @ z.T / temperature, match[:, pick].T)
    # parts: mean pixel similarity per part (not renormalised: it *is* the mean cosine)
    part_key = batch["part_key"]  # (B, P)
    part_mean = _pooled(features, batch["part_weights"])  # (B, P, D)
    valid = (part_key >= 0) & (batch["part_weights"].sum(dim=(2, 3)) >= config.min_part_cells)
    loss_parts = torch.zeros((), device=features.device)
    multi = valid.sum(dim=1) >= 2
    if multi.any():
        key_caps = tensors["part_caption_of_key"]  # (n_keys, T) caption indices
        choice = torch.randint(key_caps.shape[1], part_key.shape, generator=generator)
        caption = key_caps[part_key.clamp_min(0), choice]  # (B, P)
        part_text = tensors["part_embeddings"][caption]  # (B, P, D)
        logits = torch.einsum("bpd,bqd->bpq", part_text, part_mean) / temperature
        logits = logits.masked_fill(~valid[:, None, :], float("-inf"))
        rows = valid & multi[:, None]
        target = torch.arange(part_key.shape[1]).expand_as(part_key)
        loss_region = F.cross_entropy(logits[rows], target[rows])
        part_unit = F.normalize(part_mean[valid], dim=1)
        part_match = part_key[valid][:, None] == tensors["part_key"][None]
        loss_bank = _multi_positive_nce(
            part_unit @ tensors["part_embeddings"].T / temperature, part_match
        )
        loss_parts = loss_region + loss_bank
    loss = loss_image_text + loss_text_image + config.part_loss_weight * loss_parts
    return loss, {
        "image_text": loss_image_text.item(),
        "text_image": loss_text_image.item(),
        "parts": loss_parts.item(),
    }


def _flip(batch: dict[str, torch.Tensor], rows: torch.Tensor) -> None:
    """Mirror the selected crops left-right, images and weight maps alike (in place)."""
    batch["crops"][rows] = batch["crops"][rows].flip(2)
    batch["object_weights"][rows] = batch["object_weights"][rows].flip(2)
    batch["part_weights"][rows] = batch["part_weights"][rows].flip(3)


def train_encoder(
    data: dict[str, np.ndarray],
    bank: CaptionBank,
    architecture: EncoderArchitecture,
    config: TrainingConfig,
    seed: int,
    deadline_s: float,
) -> tuple[CropEncoder, dict[str, Any]]:
    """Train a fresh `CropEncoder` on `data` until `config.epochs` or `deadline_s` (monotonic)."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    encoder = CropEncoder(architecture)
    assert bank.object_embeddings is not None and bank.part_embeddings is not None
    n_templates = len(PART_TEMPLATES)
    part_caption_of_key = np.arange(len(bank.part_key)).reshape(-1, n_templates)
    tensors = {
        "object_embeddings": torch.from_numpy(bank.object_embeddings),
        "part_embeddings": torch.from_numpy(bank.part_embeddings),
        "object_category": torch.tensor(bank.object_category),
        "object_colour": torch.tensor(bank.object_colour),
        "part_key": torch.tensor(bank.part_key),
        "part_caption_of_key": torch.from_numpy(part_caption_of_key),
    }
    views = np.unique(data["view"])
    rows_of_view = {int(v): np.flatnonzero(data["view"] == v) for v in views}
    steps_per_epoch = int(np.ceil(len(views) / config.batch_views))
    optimiser = torch.optim.AdamW(
        encoder.parameters(), lr=config.learning_rate, weight_decay=config.weight_decay
    )
    schedule = torch.optim.lr_scheduler.OneCycleLR(
        optimiser,
        max_lr=config.learning_rate,
        total_steps=steps_per_epoch * config.epochs,
        pct_start=0.15,
    )
    history: list[dict[str, float]] = []
    epochs_done = 0
    stopped_early = False
    encoder.train()
    for epoch in range(config.epochs):
        order = rng.permutation(views)
        totals = {"loss": 0.0, "image_text": 0.0, "text_image": 0.0, "parts": 0.0}
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{config.epochs}")
        for step in bar:
            chosen = order[step * config.batch_views : (step + 1) * config.batch_views]
            rows = np.concatenate([rows_of_view[int(v)] for v in chosen])
            batch = {
                "crops": torch.from_numpy(data["crops"][rows]),
                "object_weights": torch.from_numpy(data["object_weights"][rows].astype(np.float32)),
                "part_weights": torch.from_numpy(data["part_weights"][rows].astype(np.float32)),
                "part_key": torch.from_numpy(data["part_key"][rows]),
                "category": torch.from_numpy(data["category"][rows].astype(np.int64)),
                "colour": torch.from_numpy(data["colour"][rows].astype(np.int64)),
            }
            _flip(batch, torch.from_numpy(rng.random(len(rows)) < 0.5))
            loss, parts = _batch_loss(encoder, batch, tensors, config, generator)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            schedule.step()
            totals["loss"] += float(loss)
            for k, v in parts.items():
                totals[k] += v
            bar.set_postfix(loss=f"{float(loss):.3f}")
            if time.monotonic() > deadline_s:
                stopped_early = True
                break
        done = step + 1
        history.append({k: round(v / done, 4) for k, v in totals.items()})
        log.info("epoch %d: %s", epoch + 1, history[-1])
        epochs_done += 1
        if stopped_early:
            log.warning("time budget reached during epoch %d; stopping", epoch + 1)
            break
    encoder.eval()
    return encoder, {"epochs_done": epochs_done, "stopped_early": stopped_early, "history": history}


# ---- held-out evaluation -------------------------------------------------------------------
def _mask_pooled(features: Any, mask: np.ndarray) -> np.ndarray:
    """The mask-pooled feature `(D,)`: mean of the pixels' features, renormalised.

    As the segmenter scores a cluster.
    """
    v, u = np.nonzero(mask)
    pooled = features.sample(np.stack([u, v], axis=1)).mean(axis=0)
    return pooled / max(float(np.linalg.norm(pooled)), 1e-8)


def _mean_similarity(features: Any, mask: np.ndarray, text: np.ndarray) -> float:
    """Mean over the mask's pixels of their feature's cosine with `text: (D,)`."""
    v, u = np.nonzero(mask)
    return float((features.sample(np.stack([u, v], axis=1)) @ text).mean())


def evaluate_backend(
    backend: EmbeddedBackend,
    scene_seeds: Sequence[int],
    part_seeds: Sequence[int],
    *,
    min_object_px: int = TRAINING.min_object_px,
    padding_fraction: float = TRAINING.eval_padding_fraction,
    min_pad_px: int = TRAINING.eval_min_pad_px,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Held-out metrics of a backend on scenes rendered at 640x480 (seeds must be held out).

    Selection: for each object of each 3-object scene, its first wrist view (`test_views`);
    every object visible there is a candidate, cropped at its ground-truth box padded by
    max(`padding_fraction`, `min_pad_px`) like the segmenter's; the prompt picks the
    candidate whose mask-pooled crop feature is most similar. Category prompts: "the {name}",
    "a {colour} {name}"; paraphrases: `HELD_OUT_PARAPHRASES`. Parts: one-object scenes of
    a mug and of a hammer per part seed, the first wrist view that shows both parts;
    success when handle pixels' mean similarity to "the handle of a mug/hammer" beats the
    other part's pixels'.
    """
    if any(s >= TRAINING_SEED_MIN for s in list(scene_seeds) + list(part_seeds)):
        raise BadRequestError(f"held-out seeds must be below {TRAINING_SEED_MIN}")
    library = default_library()
    named = {"hits": 0, "total": 0}
    paraphrased = {"hits": 0, "total": 0}
    failures: list[str] = []
    for seed in tqdm(scene_seeds, desc="held-out scenes", disable=not show_progress):
        try:
            scene = make_scene(int(seed), n_objects=3)
        except SceneError:  # three objects that do not fit on the table
            continue
        with direct_client() as client_id:
            build_world(scene, client_id)
            for target in scene.objects:
                T_world_camera = test_views(scene, target.name)[0]
                rgb = render_observation(client_id, T_world_camera).rgb
                truth = render_ground_truth_mask(client_id, T_world_camera)
                masks = {o.name: truth.mask(o.name) for o in scene.objects}
                visible = [n for n, m in masks.items() if m.sum() >= min_object_px]
                if target.name not in visible or len(visible) < 2:
                    continue
                boxes = [
                    padded_box(_box_of(masks[n]), padding_fraction, min_pad_px, rgb.shape)
                    for n in visible
                ]
                features = backend.encode_crops(rgb, boxes)
                pooled = np.stack(
                    [_mask_pooled(f, masks[n]) for f, n in zip(features, visible, strict=True)]
                )  # (candidates, D)
                colour = library.build(target.category, target.seed).colour_word
                prompts = {
                    "named": [
                        f"the {target.category}",
                        f"{article(colour)} {colour} {target.category}",
                    ],
                    "paraphrased": held_out_prompts(target.category, colour),
                }
                for kind, texts in prompts.items():
                    if not texts:
                        continue
                    counter = named if kind == "named" else paraphrased
                    for prompt, text in zip(texts, backend.encode_text(texts), strict=True):
                        scores = pooled @ text
                        hit = visible[int(np.argmax(scores))] == target.name
                        counter["hits"] += int(hit)
                        counter["total"] += 1
                        if not hit:
                            failures.append(
                                f"seed {seed}: {prompt!r} -> {visible[int(np.argmax(scores))]}"
                            )
    parts: dict[str, dict[str, int]] = {}
    for category, other in PART_CHECK_CATEGORIES.items():
        parts[category] = {"hits": 0, "total": 0}
        prompt = f"the handle of {article(category)} {category}"
        text = backend.encode_text([prompt])[0]
        for seed in tqdm(part_seeds, desc=f"held-out {category}s", disable=not show_progress):
            scene = make_scene(int(seed), [category])
            with direct_client() as client_id:
                build_world(scene, client_id)
                for T_world_camera in test_views(scene, category):
                    truth = render_ground_truth_mask(client_id, T_world_camera)
                    handle, rest = truth.mask(category, "handle"), truth.mask(category, other)
                    if handle.sum() >= 30 and rest.sum() >= 30:
                        break
                else:
                    continue
                rgb = render_observation(client_id, T_world_camera).rgb
                whole = truth.mask(category)
                box = padded_box(_box_of(whole), padding_fraction, min_pad_px, rgb.shape)
                crop_features = backend.encode_crop(rgb, box)
                hit = _mean_similarity(crop_features, handle, text) > _mean_similarity(
                    crop_features, rest, text
                )
                parts[category]["hits"] += int(hit)
                parts[category]["total"] += 1
    part_hits = sum(p["hits"] for p in parts.values())
    part_total = sum(p["total"] for p in parts.values())

    def rate(counter: dict[str, int]) -> float:
        return round(counter["hits"] / max(counter["total"], 1), 4)

    return {
        "named_selection": rate(named),
        "named_trials": named["total"],
        "paraphrase_selection": rate(paraphrased),
        "paraphrase_trials": paraphrased["total"],
        "part_handle": round(part_hits / max(part_total, 1), 4),
        "part_trials": part_total,
        "part_by_category": {k: rate(v) for k, v in parts.items()},
        "failures": failures[:30],
    }


# ---- entry points --------------------------------------------------------------------------
def train_vision(
    seed: int,
    out_path: Path = DEFAULT_WEIGHTS_PATH,
    *,
    config: TrainingConfig = TRAINING,
    architecture: EncoderArchitecture | None = None,
    evaluate: bool = True,
) -> dict[str, Any]:
    """Render data, train the crop encoder, save it to `out_path`; the metrics dict.

    Deterministic data for a seed (scene seeds from `TRAINING_SEED_MIN + seed * 10_000`);
    training itself is seeded but stops at the time budget `config.minutes`.
    """
    if seed < 0 or seed >= 1000:
        raise BadRequestError(f"seed must be in 0..999 (it picks the training scenes), got {seed}")
    architecture = architecture or EncoderArchitecture()
    torch.set_num_threads(2)
    start = time.monotonic()
    deadline = start + 60.0 * config.minutes
    text_model = load_text_model("cpu")
    bank = embed_caption_bank(build_caption_bank(), text_model)
    log.info("%d object and %d part captions", len(bank.object_texts), len(bank.part_texts))
    data = generate_training_data(seed, config, bank, architecture)
    data_s = time.monotonic() - start
    log.info("%d crops from %d scenes in %.0f s", len(data["crops"]), config.n_scenes, data_s)
    encoder, summary = train_encoder(data, bank, architecture, config, seed, deadline)
    train_s = time.monotonic() - start - data_s
    metrics: dict[str, Any] = {
        "seed": seed,
        "crops": int(len(data["crops"])),
        "scenes": config.n_scenes,
        "scene_seeds": [
            TRAINING_SEED_MIN + seed * 10_000,
            TRAINING_SEED_MIN + seed * 10_000 + config.n_scenes - 1,
        ],
        "object_captions": len(bank.object_texts),
        "part_captions": len(bank.part_texts),
        "data_s": round(data_s, 1),
        "train_s": round(train_s, 1),
        "torch_threads": torch.get_num_threads(),
        "config": asdict(config),
        **summary,
    }
    save_weights(
        Path(out_path), encoder, caption_version=CAPTION_VERSION, training=_jsonable(metrics)
    )
    if evaluate:
        backend = EmbeddedBackend(encoder, text_model)
        eval_start = time.monotonic()
        metrics["held_out"] = evaluate_backend(
            backend,
            range(1, config.eval_scenes + 1),
            range(config.eval_part_seed0, config.eval_part_seed0 + config.eval_part_objects),
        )
        metrics["eval_s"] = round(time.monotonic() - eval_start, 1)
        save_weights(
            Path(out_path), encoder, caption_version=CAPTION_VERSION, training=_jsonable(metrics)
        )
    log.info("saved %s (%.1f MB)", out_path, Path(out_path).stat().st_size / 1e6)
    return metrics


def _jsonable(value: Any) -> Any:
    """`value` through JSON, so the weights file holds only plain types (weights_only load)."""
    return json.loads(json.dumps(value, default=str))


def train_vision_main(argv: list[str] | None = None) -> int:
    """`lensdff train-vision`: train and save the embedded backend's vision weights."""
    parser = argparse.ArgumentParser(
        prog="lensdff train-vision", description="Train the embedded crop encoder (CPU, minutes)."
    )
    parser.add_argument("--seed", type=int, default=0, help="training seed (picks scenes), 0..999")
    parser.add_argument("--out", type=Path, default=DEFAULT_WEIGHTS_PATH, help="weights file")
    parser.add_argument("--epochs", type=int, default=TRAINING.epochs)
    parser.add_argument("--scenes", type=int, default=TRAINING.n_scenes, help="training scenes")
    parser.add_argument("--minutes", type=float, default=TRAINING.minutes, help="time budget")
    parser.add_argument("--workers", type=int, default=TRAINING.workers, help="render processes")
    parser.add_argument("--no-eval", action="store_true", help="skip the held-out metrics")
    parser.add_argument("--metrics", type=Path, default=None, help="also write metrics JSON here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    config = TrainingConfig(
        **{
            **asdict(TRAINING),
            "epochs": args.epochs,
            "n_scenes": args.scenes,
            "minutes": args.minutes,
            "workers": args.workers,
        }
    )
    metrics = train_vision(args.seed, args.out, config=config, evaluate=not args.no_eval)
    text = json.dumps(_jsonable(metrics), indent=2)
    if args.metrics is not None:
        args.metrics.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(train_vision_main())
