"""The distill service's verbs called directly (no Zenoh): backends never mix."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from lensdff.distill.config import DistillSettings
from lensdff.distill.retrieval import single_view
from lensdff.distill.service import DistillService
from lensdff.distill.views import Cloud
from lensdff.shared import messages as m
from lensdff.shared.config import RuntimeSettings
from lensdff.shared.deadline import within
from lensdff.shared.errors import BadRequestError, NotFoundError, RequestTimeoutError

D = 16


def _cloud(rng: np.random.Generator, n: int = 400) -> m.ObjectCloud:
    normals = rng.normal(size=(n, 3)).astype(np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    features = rng.normal(size=(n, D)).astype(np.float32)
    features /= np.linalg.norm(features, axis=1, keepdims=True)
    return m.ObjectCloud(
        points_world=(0.04 * normals + [0.0, 0.0, 0.05]).astype(np.float32),
        normals_world=normals,
        colors_rgb=np.zeros((n, 3), np.uint8),
        features=features.astype(np.float16),
    )


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=D).astype(np.float32)
    return v / np.linalg.norm(v)


def _add(service: DistillService, backend: str, rng: np.random.Generator) -> str:
    T = np.eye(4)
    T[:3, 3] = [0.0, -0.12, 0.05]
    reply = service.add(
        m.DemoAddRequest(
            object_name="ball",
            prompt="a ball",
            primitive="tripod",
            backend=backend,
            language_feature=_unit(rng),
            views=[_cloud(rng), _cloud(rng)],
            grasp=m.Grasp(
                primitive="tripod",
                T_world_palm=T,
                joints_pre_rad=np.zeros(15),
                joints_target_rad=np.zeros(15),
            ),
        )
    )
    return reply.demo.demo_id


@pytest.fixture
def service(tmp_path: Path) -> DistillService:
    return DistillService(RuntimeSettings(), DistillSettings(data_dir=tmp_path))


def test_field_uses_only_demos_of_the_requests_backend(service: DistillService) -> None:
    rng = np.random.default_rng(0)
    old = _add(service, "embedded-minilm-v1@00000000", rng)
    new = _add(service, "embedded-minilm-v1@11111111", rng)
    request = m.FieldRequest(
        primitive="tripod",
        backend="embedded-minilm-v1@11111111",
        test_views=[_cloud(rng)],
        test_language_feature=_unit(rng),
    )
    reply = service.field(request)
    assert reply.demo.demo_id == new and set(reply.retrieval_scores) == {new}
    assert reply.demo_field.scalars is not None and reply.demo_field.direction is not None
    with pytest.raises(BadRequestError, match="feature spaces differ"):
        service.field(request.model_copy(update={"demo_id": old}))
    with pytest.raises(NotFoundError, match="record the demos again"):
        service.field(request.model_copy(update={"backend": "clip:vit-b-16"}))


def test_tau_is_read_and_set_through_the_service(tmp_path: Path) -> None:
    """`lensdff tune tau` sets the threshold through the `tau` verb, so it reaches a
    distill on another host; the next `field` request and a restarted service use it."""
    backend = "embedded-minilm-v1@44444444"
    service = DistillService(RuntimeSettings(), DistillSettings(data_dir=tmp_path))
    default = service.tau_verb(m.TauRequest(backend=backend))
    assert (default.backend, default.tuned) == ("embedded-minilm-v1", False)
    assert default.tau == service.config.tau_for("embedded-minilm-v1")
    stored = service.tau_verb(m.TauRequest(backend=backend, tau=0.4))
    assert (stored.backend, stored.tau, stored.tuned) == ("embedded-minilm-v1", 0.4, True)
    rng = np.random.default_rng(4)
    _add(service, backend, rng)
    request = m.FieldRequest(
        primitive="tripod",
        backend=backend,
        test_views=[_cloud(rng)],
        test_language_feature=_unit(rng),
    )
    assert service.field(request).tau == 0.4
    restarted = DistillService(RuntimeSettings(), DistillSettings(data_dir=tmp_path))
    assert restarted.tau_verb(m.TauRequest(backend=backend)).tau == 0.4
    clip = restarted.tau_verb(m.TauRequest(backend="clip:/weights/vit-b16"))
    assert (clip.backend, clip.tau, clip.tuned) == ("clip", 0.63, False)  # the paper's
    with pytest.raises(ValueError, match="less than or equal to 1"):
        m.TauRequest(backend=backend, tau=1.5)
    with pytest.raises(ValueError):
        m.TauRequest(backend=backend, tau=float("nan"))


def test_tau_of_another_backend_is_refused(tmp_path: Path) -> None:
    service = DistillService(
        RuntimeSettings(), DistillSettings(data_dir=tmp_path, backend="embedded-minilm-v1@55555555")
    )
    with pytest.raises(BadRequestError, match="feature spaces differ"):
        service.tau_verb(m.TauRequest(backend="clip:/weights/vit-b16", tau=0.5))
    assert not (tmp_path / "tau.json").exists()


def test_a_single_view_of_the_demo_can_be_used(service: DistillService) -> None:
    rng = np.random.default_rng(1)
    demo_id = _add(service, "embedded-minilm-v1@22222222", rng)
    request = m.FieldRequest(
        primitive="tripod",
        backend="embedded-minilm-v1@22222222",
        test_views=[_cloud(rng)],
        test_language_feature=_unit(rng),
    )
    fused = service.field(request)
    first = service.field(request.model_copy(update={"demo_view": 0}))
    assert 0 < len(first.demo_field.points_world) < len(fused.demo_field.points_world)
    with pytest.raises(BadRequestError, match="demo_view 5 is out of range"):
        service.field(request.model_copy(update={"demo_id": demo_id, "demo_view": 5}))


def test_the_single_view_is_counted_among_the_recorded_views() -> None:
    """A demo whose first camera did not see the object starts at its second camera."""
    rng = np.random.default_rng(2)
    view_index = np.repeat([1, 2, 3], 4)  # camera 0 recorded nothing
    cloud = Cloud(
        points_world=rng.normal(size=(12, 3)).astype(np.float32),
        normals_world=np.tile(np.float32([0, 0, 1]), (12, 1)),
        colors_rgb=np.zeros((12, 3), np.uint8),
        features=rng.normal(size=(12, 4)).astype(np.float32),
        view_index=view_index,
    )
    first = single_view(cloud, 0, "apple-pinch-1")
    assert len(first.points_world) == 4 and set(first.view_index.tolist()) == {1}
    assert set(single_view(cloud, 2, "apple-pinch-1").view_index.tolist()) == {3}
    with pytest.raises(BadRequestError, match="has 3 recorded views"):
        single_view(cloud, 3, "apple-pinch-1")


def test_validated_retrieval_follows_the_tallies_and_language_ignores_them(
    service: DistillService,
) -> None:
    rng = np.random.default_rng(3)
    backend = "embedded-minilm-v1@33333333"
    first, second = _add(service, backend, rng), _add(service, backend, rng)
    request = m.FieldRequest(
        primitive="tripod",
        backend=backend,
        test_views=[_cloud(rng)],
        test_language_feature=_unit(rng),
    )
    by_language = service.field(request)
    assert by_language.retrieval_validated == {}  # no tallies yet: the paper's rule
    best = by_language.demo.demo_id
    other = second if best == first else first
    reply = service.set_validation(m.DemoValidationRequest(demo_id=other, held=9, grasps=10))
    assert (reply.demo.validation_held, reply.demo.validation_grasps) == (9, 10)
    service.set_validation(m.DemoValidationRequest(demo_id=best, held=1, grasps=10))
    validated = service.field(request)
    assert validated.demo.demo_id == other
    assert validated.retrieval_validated[other] > validated.retrieval_validated[best]
    language = service.field(request.model_copy(update={"retrieval": "language"}))
    assert language.demo.demo_id == best and language.retrieval_validated == {}
    with pytest.raises(NotFoundError, match="no-such-demo"):
        service.set_validation(m.DemoValidationRequest(demo_id="no-such-demo", held=1, grasps=2))


def test_past_its_deadline_a_demo_is_not_stored_and_field_stops(service: DistillService) -> None:
    """A request whose deadline has passed stops with `timeout`: `demos/add` writes nothing
    (its caller may send the demo again), `field` does not align."""
    rng = np.random.default_rng(1)
    backend = "embedded-minilm-v1@00000000"
    with within(time.monotonic() - 0.01), pytest.raises(RequestTimeoutError):
        _add(service, backend, rng)
    assert service.list(m.DemoListRequest()).demos == []
    stored = _add(service, backend, rng)  # outside a request: no deadline
    # The store itself checks before it writes (a deadline passed while fusing, or while
    # waiting for the store's lock).
    copy = replace(service.store.get(stored), demo_id=None)
    with within(time.monotonic() - 0.01), pytest.raises(RequestTimeoutError, match="nothing"):
        service.store.add(copy)
    assert [d.demo_id for d in service.list(m.DemoListRequest()).demos] == [stored]
    request = m.FieldRequest(
        primitive="tripod",
        backend=backend,
        test_views=[_cloud(rng), _cloud(rng)],
        test_language_feature=_unit(rng),
    )
    with within(time.monotonic() - 0.01), pytest.raises(RequestTimeoutError):
        service.field(request)
    assert service.field(request).demo_field.scalars is not None
