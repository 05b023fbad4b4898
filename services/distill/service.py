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

Settings in `config.py`; view fusion in `views.py`, Eq. 1-3 in `domain.py`, demo retrieval
in `retrieval.py`, the store and tau.json in `store.py`.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from lensdff.distill.config import DistillSettings, add_distill_arguments
from lensdff.distill.domain import (
    MINILM_BACKEND,
    DistillConfig,
    align,
    fuse_demo_views,
    fuse_test_views,
)
from lensdff.distill.retrieval import check_demo, choose_demo, demo_grasp_feature, single_view
from lensdff.distill.store import DemoRecord, DemoStore, TauTable, tau_key
from lensdff.distill.views import Cloud
from lensdff.shared import messages
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.errors import BadRequestError
from lensdff.shared.grasping.features import FeatureField
from lensdff.shared.hand.grasp import grasp_from_pose_np, pose_from_grasp_np
from lensdff.shared.runtime import Service, run_service

log = logging.getLogger(__name__)


def cloud_of(message: messages.ObjectCloud) -> Cloud:
    return Cloud(message.points_world, message.normals_world, message.colors_rgb, message.features)


def field_message(field: FeatureField) -> messages.FeatureField:
    assert field.normals is not None  # distill's fields keep the clouds' normals
    return messages.FeatureField(
        points_world=np.asarray(field.points, np.float32),
        normals_world=np.asarray(field.normals, np.float32),
        scalars=None if field.scalars is None else np.asarray(field.scalars, np.float32),
        direction=None if field.direction is None else np.asarray(field.direction, np.float32),
        features=None if field.features is None else np.asarray(field.features, np.float16),
    )


def grasp_of(record: DemoRecord) -> messages.Grasp:
    _, T_world_palm = pose_from_grasp_np(np.asarray(record.grasp, np.float64))
    # Re-orthonormalised by the 6D decoding; float32 storage leaves ~1e-7 error.
    return messages.Grasp(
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
            self.config = replace(self.config, retrieval=self.distill.retrieval)
        self.store = DemoStore(self.distill.data_dir, backend=self.distill.backend)
        self.taus = TauTable(self.distill.data_dir)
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

    def tau_verb(self, request: messages.TauRequest) -> messages.TauReply:
        """Read the threshold a backend's `field` requests use, or set it (atomically)."""
        key = tau_key(request.backend)
        if request.tau is not None:
            self.store.check_backend(request.backend, "this tau was measured with demos that")
            self.taus.set(key, request.tau)
            log.info("tau for %s set to %.3f (%s)", key, request.tau, self.taus.path)
        tau = self.taus.tau(request.backend, self.config.tau_for)
        return messages.TauReply(backend=key, tau=tau, tuned=key in self.taus.read())

    # ---- verbs ---------------------------------------------------------------------
    def add(self, request: messages.DemoAddRequest) -> messages.DemoAddReply:
        self.store.check_backend(request.backend, "the demo's features")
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
        fused = fuse_demo_views([cloud_of(v) for v in request.views], self.config, request.voxel_m)
        grasp = request.grasp
        record = DemoRecord.of_cloud(
            fused,
            object_name=request.object_name,
            prompt=request.prompt,
            primitive=request.primitive,
            backend=request.backend,
            language_feature=request.language_feature,
            grasp=grasp_from_pose_np(grasp.joints_target_rad, grasp.T_world_palm),
            grasp_joints_pre=grasp.joints_pre_rad,
            grasp_joints_target=grasp.joints_target_rad,
            grasp_feature=demo_grasp_feature(fused, grasp.T_world_palm, grasp.joints_target_rad),
        )
        return messages.DemoAddReply(demo=self.store.add(record))

    def list(self, request: messages.DemoListRequest) -> messages.DemoList:
        return messages.DemoList(demos=self.store.list(request.primitive, request.object_name))

    def get(self, request: messages.DemoGetRequest) -> messages.DemoGetReply:
        record = self.store.get(request.demo_id)
        return messages.DemoGetReply(
            demo=record.summary(),
            cloud=messages.ObjectCloud(
                points_world=record.points_world,
                normals_world=record.normals_world,
                colors_rgb=record.colors_rgb,
                features=record.features,
            ),
            language_feature=record.language_feature,
            grasp=grasp_of(record),
        )

    def delete(self, request: messages.DemoDeleteRequest) -> messages.DemoDeleteReply:
        self.store.delete(request.demo_id)
        return messages.DemoDeleteReply(demo_id=request.demo_id)

    def set_validation(
        self, request: messages.DemoValidationRequest
    ) -> messages.DemoValidationReply:
        summary = self.store.set_validation(request.demo_id, request.held, request.grasps)
        return messages.DemoValidationReply(demo=summary)

    def field(self, request: messages.FieldRequest) -> messages.FieldReply:
        timings: dict[str, float] = {}
        started = time.perf_counter()
        test_views = [cloud_of(v) for v in request.test_views]
        test = fuse_test_views(test_views, self.config, request.voxel_m)
        timings["fuse"] = time.perf_counter() - started
        t0 = time.perf_counter()
        ranking = None
        if request.demo_id is None:
            ranking = choose_demo(
                self.store.list(primitive=request.primitive),
                self.store.candidates(request.primitive),
                request.test_language_feature,
                primitive=request.primitive,
                backend=request.backend,
                exclude_objects=request.exclude_objects,
                rule=request.retrieval or self.config.retrieval,
                validation=self.store.validation(),
                prior_grasps=self.config.validation_prior_grasps,
            )
        demo_id = ranking.best if ranking is not None else request.demo_id
        assert demo_id is not None
        record = self.store.get(demo_id)
        demo = record.summary()
        check_demo(demo, request.backend, request.primitive)
        timings["retrieve"] = time.perf_counter() - t0
        demo_cloud = record.cloud()
        if request.demo_view is not None:
            demo_cloud = single_view(demo_cloud, request.demo_view, demo_id)
        t0 = time.perf_counter()
        tau_for = self.config.tau_for  # the backend's default, where tau.json has none
        pair = align(
            demo_cloud,
            record.language_feature,
            test,
            request.test_language_feature,
            request.mode,
            request.tau if request.tau is not None else self.taus.tau(request.backend, tau_for),
        )
        timings["align"] = time.perf_counter() - t0
        demo_field, test_field = field_message(pair.demo), field_message(pair.test)
        timings["total"] = time.perf_counter() - started
        return messages.FieldReply(
            demo=demo,
            demo_grasp=grasp_of(record),
            demo_field=demo_field,
            test_field=test_field,
            similarity=float(pair.s),
            tau=float(pair.tau),
            branch=pair.branch,  # type: ignore[arg-type]
            retrieval_scores=ranking.scores() if ranking is not None else {},
            retrieval_validated=ranking.validated() if ranking is not None else {},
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
