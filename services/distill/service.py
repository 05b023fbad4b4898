"""Distill service, Zenoh endpoints: the demo store and feature-field alignment.

Verbs (contracts in `lensdff.shared.verbs`):
- `demos/add`: perceived views of a demo + prompt + primitive + expert grasp -> fused
  cloud with raw features, stored atomically (with the demo grasp's mean raw feature for
  retrieval); refused when the views come from another vision-language backend.
- `demos/list`, `demos/get`, `demos/delete`.
- `demos/validation`: a demo's validation tally (held of grasps), which "validated"
  retrieval ranks by (`lensdff tune demos` measures and sends it).
- `tau`: read or set a backend's Eq. 2 threshold, kept in `<data dir>/tau.json`
  (`lensdff tune tau` sets the one it measured).
- `field`: test cloud(s) + the test prompt's feature + primitive + mode -> the retrieved
  demo and both fields aligned at query time (Eq. 1-3), in rank-one form.

Settings (flag, environment, default):
- `--data-dir`, `LENSDFF_DATA_DIR`, `~/.lensdff/data`: where the store lives.
- `--backend`, `LENSDFF_DISTILL_BACKEND`, unset: if set, the only vision-language backend
  whose demos this service stores. Either way a test cloud is only ever aligned with
  demos of its own backend (features of different backends, or of the same network
  retrained, live in different spaces: the embedded backend's name carries its weights'
  digest).
- `LENSDFF_DISTILL_RETRIEVAL`, "validated": how `field` picks a demo when the request
  names none (`DistillConfig.retrieval`); "language" is the paper's rule.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from lensdff.distill.domain import (
    MINILM_BACKEND,
    Cloud,
    DistillConfig,
    align,
    fuse_views,
    retrieve,
)
from lensdff.distill.domain import FeatureField as DomainField
from lensdff.distill.store import DemoRecord, DemoStore
from lensdff.shared.config import RuntimeSettings, lensdff_home
from lensdff.shared.errors import BadRequestError, NotFoundError
from lensdff.shared.grasping.features import FeatureField as GraspField
from lensdff.shared.grasping.features import mean_grasp_feature
from lensdff.shared.hand.grasp import grasp_from_pose_np, pose_from_grasp_np
from lensdff.shared.messages import (
    RETRIEVAL_RULES,
    DemoAddReply,
    DemoAddRequest,
    DemoDeleteReply,
    DemoDeleteRequest,
    DemoGetReply,
    DemoGetRequest,
    DemoList,
    DemoListRequest,
    DemoValidationReply,
    DemoValidationRequest,
    FeatureField,
    FieldReply,
    FieldRequest,
    Grasp,
    ObjectCloud,
    TauReply,
    TauRequest,
)
from lensdff.shared.runtime import Service, run_service

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistillSettings:
    data_dir: Path
    backend: str | None = None  # None: store demos of any backend
    retrieval: str | None = None  # None: DistillConfig's

    @classmethod
    def from_env(
        cls, args: argparse.Namespace | None = None, env: dict[str, str] | None = None
    ) -> DistillSettings:
        env = dict(os.environ) if env is None else env
        data_dir = getattr(args, "data_dir", None) or env.get("LENSDFF_DATA_DIR")
        if not data_dir:
            data_dir = str(lensdff_home(env) / "data")
        backend = getattr(args, "backend", None) or env.get("LENSDFF_DISTILL_BACKEND")
        retrieval = env.get("LENSDFF_DISTILL_RETRIEVAL") or None
        if retrieval is not None and retrieval not in RETRIEVAL_RULES:
            raise BadRequestError(
                f"LENSDFF_DISTILL_RETRIEVAL={retrieval!r}: expected one of {RETRIEVAL_RULES}"
            )
        return cls(Path(data_dir).expanduser(), backend or None, retrieval)


def add_distill_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("distill")
    group.add_argument("--data-dir", default=None, help="demo store folder [LENSDFF_DATA_DIR]")
    group.add_argument(
        "--backend", default=None, help="accepted vision-language backend [LENSDFF_DISTILL_BACKEND]"
    )


TAU_FILE = "tau.json"  # {backend name: tau}, written by `lensdff tune tau`


def read_tau_file(path: Path) -> dict[str, float]:
    """Tuned thresholds; a missing file is empty, a malformed one an error naming it."""
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
        tuned = {str(k): float(v) for k, v in data.items()}
    except (ValueError, TypeError, AttributeError) as error:
        raise BadRequestError(f"{path}: not a JSON object of backend -> tau ({error})") from None
    for backend, tau in tuned.items():
        if not -1.0 <= tau <= 1.0:
            raise BadRequestError(f"{path}: tau for {backend!r} is {tau}, outside [-1, 1]")
    return tuned


def write_tau_file(path: Path, backend: str, tau: float) -> None:
    """Set one backend's tau, atomically (temp file + rename)."""
    tuned = read_tau_file(path)
    tuned[backend] = float(tau)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".tmp")
    temporary.write_text(json.dumps(tuned, indent=2, sort_keys=True))
    os.replace(temporary, path)


def tau_key(backend: str) -> str:
    """The tau table's key of a backend: CLIP backends (`clip:<weights>`) share the paper's
    CLIP tau; the embedded one (`embedded-minilm-v1@<weights digest>`) its family's."""
    if backend.startswith("clip:"):
        return "clip"
    return backend.split("@", 1)[0]


def single_view(cloud: Cloud, view: int, demo_id: str) -> Cloud:
    """The points of a fused demo cloud that came from its `view`-th recorded view, in
    camera order (ablation). A view where perception did not find the object was not
    recorded, so 0 is the first view that saw it."""
    if cloud.view_index is None:
        raise BadRequestError(f"demo {demo_id!r} does not record which view each point came from")
    recorded = sorted(set(np.asarray(cloud.view_index).tolist()))
    if view >= len(recorded):
        raise BadRequestError(
            f"demo_view {view} is out of range: demo {demo_id!r} has {len(recorded)} recorded "
            f"views (cameras {recorded}); demo_view counts them from 0"
        )
    keep = np.asarray(cloud.view_index) == recorded[view]
    return Cloud(
        points_world=cloud.points_world[keep],
        normals_world=cloud.normals_world[keep],
        colors_rgb=cloud.colors_rgb[keep],
        features=cloud.features[keep],
        view_index=np.asarray(cloud.view_index)[keep],
    )


def cloud_of(message: ObjectCloud) -> Cloud:
    return Cloud(
        points_world=message.points_world,
        normals_world=message.normals_world,
        colors_rgb=message.colors_rgb,
        features=message.features,
    )


def field_message(field: DomainField) -> FeatureField:
    return FeatureField(
        points_world=np.asarray(field.points_world, np.float32),
        normals_world=np.asarray(field.normals_world, np.float32),
        scalars=None if field.scalars is None else np.asarray(field.scalars, np.float32),
        direction=None if field.direction is None else np.asarray(field.direction, np.float32),
        features=None if field.features is None else np.asarray(field.features, np.float16),
    )


def grasp_of(record: DemoRecord) -> Grasp:
    _, T_world_palm = pose_from_grasp_np(np.asarray(record.grasp, np.float64))
    # Re-orthonormalised by the 6D decoding; float32 storage leaves ~1e-7 error.
    return Grasp(
        primitive=record.primitive,  # type: ignore[arg-type]
        T_world_palm=T_world_palm,
        joints_pre_rad=np.asarray(record.grasp_joints_pre, np.float64),
        joints_target_rad=np.asarray(record.grasp_joints_target, np.float64),
        demo_id=record.demo_id,
    )


class DistillService(Service):
    name = "distill"

    def __init__(
        self,
        settings: RuntimeSettings,
        distill: DistillSettings | None = None,
        config: DistillConfig | None = None,
    ) -> None:
        super().__init__(settings)
        self.distill = distill or DistillSettings.from_env()
        self.config = config or DistillConfig()
        if self.distill.retrieval is not None:
            self.config = replace(self.config, retrieval=self.distill.retrieval)  # type: ignore[arg-type]
        self.store = DemoStore(self.distill.data_dir, backend=self.distill.backend)
        self._tau_file = self.distill.data_dir / TAU_FILE
        self._tau_cache: tuple[float, dict[str, float]] | None = None
        self._tau_lock = threading.Lock()  # one writer of tau.json at a time
        log.info("demo store %s: %d demos", self.store.path, len(self.store.list()))
        for verb, handler in (
            ("demos/add", self.add),
            ("demos/list", self.list),
            ("demos/get", self.get),
            ("demos/delete", self.delete),
            ("demos/validation", self.set_validation),
            ("tau", self.tau_verb),
            ("field", self.field),
        ):
            self.serve(verb, handler)

    @classmethod
    def from_args(cls, settings: RuntimeSettings, args: argparse.Namespace) -> DistillService:
        return cls(settings, DistillSettings.from_env(args))

    def backends(self) -> dict[str, str]:
        return {
            "vision_language": self.distill.backend or "any",
            "tau_default": f"{self.config.tau_for(MINILM_BACKEND):g}",
            "store": str(self.store.path),
        }

    def tau(self, backend: str) -> float:
        """Eq. 2 threshold: the tuned one (`<data dir>/tau.json`, re-read when it changes),
        else the configured default of the backend."""
        try:
            mtime = self._tau_file.stat().st_mtime
        except FileNotFoundError:
            mtime = -1.0
        if self._tau_cache is None or self._tau_cache[0] != mtime:
            self._tau_cache = (mtime, read_tau_file(self._tau_file))
        tuned = self._tau_cache[1]
        for key in (backend, tau_key(backend)):
            if key in tuned:
                return tuned[key]
        return self.config.tau_for(tau_key(backend))

    def tau_verb(self, request: TauRequest) -> TauReply:
        """Read the threshold a backend's `field` requests use, or set it (atomically)."""
        key = tau_key(request.backend)
        if request.tau is not None:
            self._check_backend(request.backend, "this tau was measured with demos that")
            with self._tau_lock:
                write_tau_file(self._tau_file, key, request.tau)
            log.info("tau for %s set to %.3f (%s)", key, request.tau, self._tau_file)
        tuned = read_tau_file(self._tau_file)
        return TauReply(backend=key, tau=self.tau(request.backend), tuned=key in tuned)

    def _check_backend(self, backend: str, what: str) -> None:
        if self.distill.backend is not None and backend != self.distill.backend:
            raise BadRequestError(
                f"{what} were made by vision-language backend {backend!r} but this distill "
                f"service works with {self.distill.backend!r}: their feature spaces differ"
            )

    # ---- verbs ---------------------------------------------------------------------
    def add(self, request: DemoAddRequest) -> DemoAddReply:
        self._check_backend(request.backend, "the demo's features")
        dims = {v.features.shape[1] for v in request.views} | {request.language_feature.shape[0]}
        if len(dims) != 1:
            raise BadRequestError(
                "the views and the language feature disagree on the feature dimension: "
                f"{sorted(dims)}"
            )
        if request.grasp.primitive != request.primitive:
            raise BadRequestError(
                f"the grasp is a {request.grasp.primitive} grasp but the demo is "
                f"{request.primitive}"
            )
        fused = fuse_views(
            [cloud_of(v) for v in request.views],
            voxel_m=request.voxel_m if request.voxel_m is not None else self.config.voxel_m,
            prune=self.config.prune,
            prune_radius_m=self.config.prune_radius_m,
            prune_min_neighbours=self.config.prune_min_neighbours,
        )
        grasp = request.grasp
        features = np.asarray(fused.features, np.float32)
        grasp_feature = mean_grasp_feature(
            GraspField(points=fused.points_world, features=features),
            grasp.T_world_palm,
            grasp.joints_target_rad,
        )
        record = DemoRecord(
            object_name=request.object_name,
            prompt=request.prompt,
            primitive=request.primitive,
            backend=request.backend,
            points_world=np.asarray(fused.points_world, np.float32),
            normals_world=np.asarray(fused.normals_world, np.float32),
            colors_rgb=np.asarray(fused.colors_rgb, np.uint8),
            features=features.astype(np.float16),
            language_feature=request.language_feature.astype(np.float32),
            grasp=grasp_from_pose_np(grasp.joints_target_rad, grasp.T_world_palm).astype(
                np.float32
            ),
            grasp_joints_pre=grasp.joints_pre_rad.astype(np.float32),
            grasp_joints_target=grasp.joints_target_rad.astype(np.float32),
            grasp_feature=np.asarray(grasp_feature, np.float32),
            view_index=fused.view_index,
        )
        return DemoAddReply(demo=self.store.add(record))

    def list(self, request: DemoListRequest) -> DemoList:
        return DemoList(demos=self.store.list(request.primitive, request.object_name))

    def get(self, request: DemoGetRequest) -> DemoGetReply:
        record = self.store.get(request.demo_id)
        return DemoGetReply(
            demo=record.summary(),
            cloud=ObjectCloud(
                points_world=record.points_world,
                normals_world=record.normals_world,
                colors_rgb=record.colors_rgb,
                features=record.features,
            ),
            language_feature=record.language_feature,
            grasp=grasp_of(record),
        )

    def delete(self, request: DemoDeleteRequest) -> DemoDeleteReply:
        self.store.delete(request.demo_id)
        return DemoDeleteReply(demo_id=request.demo_id)

    def set_validation(self, request: DemoValidationRequest) -> DemoValidationReply:
        summary = self.store.set_validation(request.demo_id, request.held, request.grasps)
        return DemoValidationReply(demo=summary)

    def field(self, request: FieldRequest) -> FieldReply:
        timings: dict[str, float] = {}
        started = time.perf_counter()
        test = fuse_views(
            [cloud_of(v) for v in request.test_views],
            voxel_m=request.voxel_m,
            prune=len(request.test_views) > 1 and self.config.prune,
            prune_radius_m=self.config.prune_radius_m,
            prune_min_neighbours=self.config.prune_min_neighbours,
        )
        timings["fuse"] = time.perf_counter() - started
        t0 = time.perf_counter()
        scores: dict[str, float] = {}
        validated: dict[str, float] = {}
        if request.demo_id is not None:
            demo_id = request.demo_id
        else:
            demos = self.store.list(primitive=request.primitive)
            usable = {
                d.demo_id
                for d in demos
                if d.backend == request.backend and d.object_name not in request.exclude_objects
            }
            if not usable:
                others = sorted({d.backend for d in demos} - {request.backend})
                raise NotFoundError(
                    f"no {request.primitive} demo recorded with vision-language backend "
                    f"{request.backend!r}"
                    + (
                        f" (the store has {request.primitive} demos of {', '.join(others)}: "
                        "their features live in another space; record the demos again)"
                        if others
                        else "; add or record one first"
                    ),
                    details={"primitive": request.primitive, "backend": request.backend},
                )
            candidates = [c for c in self.store.candidates(request.primitive) if c[0] in usable]
            rule = request.retrieval or self.config.retrieval
            ranking = retrieve(
                candidates,
                request.test_language_feature,
                self.store.validation() if rule == "validated" else None,
                self.config.validation_prior_grasps,
            )
            demo_id = ranking.best
            scores = {r.demo_id: r.score for r in ranking.ranking}
            validated = {r.demo_id: r.validated for r in ranking.ranking if r.validated is not None}
        record = self.store.get(demo_id)
        if record.backend != request.backend:
            raise BadRequestError(
                f"demo {demo_id!r} was recorded with vision-language backend "
                f"{record.backend!r} but the test features come from {request.backend!r}: "
                "their feature spaces differ"
            )
        if record.primitive != request.primitive:
            raise BadRequestError(
                f"demo {demo_id!r} is a {record.primitive} demo, not {request.primitive}"
            )
        timings["retrieve"] = time.perf_counter() - t0
        demo_cloud = record.cloud()
        if request.demo_view is not None:
            demo_cloud = single_view(demo_cloud, request.demo_view, demo_id)
        t0 = time.perf_counter()
        pair = align(
            demo_cloud,
            record.language_feature,
            test,
            request.test_language_feature,
            request.mode,
            request.tau if request.tau is not None else self.tau(request.backend),
        )
        timings["align"] = time.perf_counter() - t0
        demo_field, test_field = field_message(pair.demo), field_message(pair.test)
        timings["total"] = time.perf_counter() - started
        return FieldReply(
            demo=record.summary(),
            demo_grasp=grasp_of(record),
            demo_field=demo_field,
            test_field=test_field,
            similarity=float(pair.s),
            tau=float(pair.tau),
            branch=pair.branch,  # type: ignore[arg-type]
            retrieval_scores=scores,
            retrieval_validated=validated,
            timings_s=timings,
        )

    def run(self) -> None:
        try:
            super().run()
        finally:
            self.store.close()


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(DistillService, argv, add_distill_arguments)


if __name__ == "__main__":
    sys.exit(main())
