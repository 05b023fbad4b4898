"""Perception service, Zenoh endpoints: RGB-D view + prompt -> the object's points, features.

Verbs (contracts in `lensdff.shared.verbs`):
- `embed_text`: prompts -> unit language features (plain JSON request works).
- `perceive`: one view + prompt -> the prompted object's cloud with raw per-point vision
  features (float16 on the wire), its mask and box, the prompt's language feature, the
  score of every candidate and the time per stage; `not_found` (with the best score) when
  no object in the view matches the prompt well enough (or, with the category check and a
  prompt naming a category the vision model was trained on, the best one looks like
  another trained category), so the caller takes the next view.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import numpy as np
from lensdff.perception.backend import VisionLanguageBackend, load_backend
from lensdff.perception.config import PerceptionConfig, add_perception_arguments
from lensdff.perception.geometric import make_segmenter
from lensdff.perception.segment import segment
from lensdff.perception.select import known_part_names, library_category_check, names_a_part
from lensdff.perception.vocabulary import trained_vocabulary
from lensdff.shared import deadline as request_deadline
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.errors import BadRequestError, RequestTimeoutError
from lensdff.shared.messages import (
    ObjectCloud,
    PerceiveReply,
    PerceiveRequest,
    TextFeatures,
    TextRequest,
)
from lensdff.shared.runtime import Service, run_service

log = logging.getLogger(__name__)


def check_prompt(prompt: str) -> str:
    text = prompt.strip()
    if not text:
        raise BadRequestError("the prompt is empty (only whitespace): name the object to find")
    return text


class PerceptionService(Service):
    name = "perception"

    def __init__(self, settings: RuntimeSettings, config: PerceptionConfig | None = None) -> None:
        # Settings first: a bad value stops the process before any model loads.
        self.config = config or PerceptionConfig.from_env()
        super().__init__(settings)
        started = time.perf_counter()
        self.backend: VisionLanguageBackend = load_backend(
            self.config.backend, self.config.weights, self.config.device
        )
        self.segmenter = make_segmenter(self.config.segmenter)
        self.part_names = known_part_names(self.backend)
        self.category_check = (
            library_category_check(self.backend) if self.config.checks_category else None
        )
        # Torch modules are not guaranteed re-entrant; one forward pass at a time.
        self._model_lock = threading.Lock()
        log.info(
            "loaded %s on %s in %.1f s",
            self.backend.name,
            self.backend.device,
            time.perf_counter() - started,
        )
        self.serve("embed_text", self.embed_text)
        self.serve("perceive", self.perceive)

    @classmethod
    def from_args(cls, settings: RuntimeSettings, args: argparse.Namespace) -> PerceptionService:
        return cls(settings, PerceptionConfig.from_env(args))

    def backends(self) -> dict[str, str]:
        return {
            "vision_language": self.backend.name,
            "feature_dim": str(self.backend.feature_dim),
            "device": self.backend.device,
            "segmenter": self.config.segmenter,
            "category_check": self._category_check_line(),
        }

    def _category_check_line(self) -> str:
        if self.category_check is None:
            return "off"
        known = "trained categories" if trained_vocabulary(self.backend) else "library names"
        return f"on ({len(self.category_check.names)} {known})"

    @contextmanager
    def _model(self) -> Iterator[None]:
        """Hold the model lock, taken within the request's deadline: a request that waited
        for the model past it is a `timeout` before any forward pass (its caller is gone)."""
        remaining = request_deadline.remaining_s()
        if not self._model_lock.acquire(timeout=-1 if remaining is None else max(0.0, remaining)):
            raise RequestTimeoutError(
                "the request ran past its deadline while waiting for the model (other "
                "requests held it); send it with a longer timeout_s or retry later"
            )
        try:
            yield
        finally:
            self._model_lock.release()

    def embed_text(self, request: TextRequest) -> TextFeatures:
        prompts = [check_prompt(p) for p in request.prompts]
        with self._model():
            features = self.backend.encode_text(prompts)
        return TextFeatures(backend=self.backend.name, features=features.astype(np.float32))

    def perceive(self, request: PerceiveRequest) -> PerceiveReply:
        prompt = check_prompt(request.prompt)
        view = request.observation
        started = time.perf_counter()
        with self._model():
            language = self.backend.encode_text([prompt])[0].astype(np.float32)
            text_s = time.perf_counter() - started
            request_deadline.check_deadline("after the prompt's language feature")
            found = segment(
                view.rgb,
                view.depth_m,
                view.K,
                view.T_world_camera,
                language,
                self.backend,
                threshold=self.config.threshold,
                segmenter=self.segmenter,
                voxel_size_m=request.voxel_m,
                category_check=self.category_check,
                part_prompt=names_a_part(prompt, self.part_names),
            )
        order = np.argsort(found.scores)[::-1]
        timings = {"text": text_s, **found.timings_s, "total": time.perf_counter() - started}
        return PerceiveReply(
            backend=self.backend.name,
            cloud=ObjectCloud(
                points_world=found.points_world.astype(np.float32),
                normals_world=found.normals_world.astype(np.float32),
                colors_rgb=found.colors_rgb.astype(np.uint8),
                features=found.features.astype(np.float16),
            ),
            mask=found.mask,
            bbox_xyxy=tuple(int(v) for v in found.bbox_xyxy),  # type: ignore[arg-type]
            language_feature=language,
            score=float(found.score),
            candidate_scores=[float(found.scores[i]) for i in order],
            timings_s=timings,
        )


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(PerceptionService, argv, add_perception_arguments)


if __name__ == "__main__":
    sys.exit(main())
