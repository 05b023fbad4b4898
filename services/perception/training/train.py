"""Contrastive training of the crop encoder, and the trainer's entry point.

InfoNCE (temperature `TrainingConfig.temperature`): mask-pooled object features vs the whole
object-caption bank (image -> text, every matching caption a positive); a caption vs the
batch's objects (text -> image: what target selection does, and a batch holds whole views,
so the competitors include the same view's neighbours); per part: a part caption vs the
object's parts (text -> region), and pooled part features vs the part-caption bank.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import asdict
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
    images_to_input,
    load_text_model,
    save_weights,
)
from lensdff.perception.evaluation import GroundTruthSelection, evaluate_perception
from lensdff.perception.training.captions import (
    PART_TEMPLATES,
    CaptionBank,
    build_caption_bank,
    embed_caption_bank,
)
from lensdff.perception.training.data import generate_training_data
from lensdff.perception.training.tunables import (
    CAPTION_VERSION,
    TRAINING,
    TRAINING_SEED_MIN,
    TrainingConfig,
)
from lensdff.shared.errors import BadRequestError
from tqdm import tqdm

log = logging.getLogger(__name__)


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
    vocabulary = bank.vocabulary()  # what the captions named: the backend's category check
    save_weights(
        Path(out_path),
        encoder,
        caption_version=CAPTION_VERSION,
        vocabulary=vocabulary,
        training=_jsonable(metrics),
    )
    if evaluate:
        backend = EmbeddedBackend(encoder, text_model, vocabulary=vocabulary)
        eval_start = time.monotonic()
        metrics["held_out"] = evaluate_held_out(backend, config)
        metrics["eval_s"] = round(time.monotonic() - eval_start, 1)
        save_weights(
            Path(out_path),
            encoder,
            caption_version=CAPTION_VERSION,
            vocabulary=vocabulary,
            training=_jsonable(metrics),
        )
    log.info("saved %s (%.1f MB)", out_path, Path(out_path).stat().st_size / 1e6)
    return metrics


def evaluate_held_out(
    backend: EmbeddedBackend, config: TrainingConfig = TRAINING
) -> dict[str, Any]:
    """The held-out metrics recorded in the weights file: ground-truth selection on scenes
    1..`eval_scenes`, the part check on `eval_part_objects` mugs and hammers."""
    return evaluate_perception(
        backend,
        range(1, config.eval_scenes + 1),
        range(config.eval_part_seed0, config.eval_part_seed0 + config.eval_part_objects),
        selection=GroundTruthSelection(
            min_object_px=config.min_object_px,
            padding_fraction=config.eval_padding_fraction,
            min_pad_px=config.eval_min_pad_px,
        ),
        part_padding_fraction=config.eval_padding_fraction,
        part_min_pad_px=config.eval_min_pad_px,
    ).metrics()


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
