"""The planner's `grasp` takes the next view when a view's object cloud is too small."""

from __future__ import annotations

import numpy as np
import pytest
from lensdff.planner.config import PlannerConfig
from lensdff.planner.grasp import Call, first_view, other_views
from lensdff.shared.errors import NotFoundError
from lensdff.shared.messages import (
    GraspRequest,
    ObjectCloud,
    Observation,
    PerceiveReply,
    PerceiveRequest,
)

D = 8


def _reply(n_points: int) -> PerceiveReply:
    rng = np.random.default_rng(n_points)
    normals = rng.normal(size=(n_points, 3))
    return PerceiveReply(
        backend="test",
        cloud=ObjectCloud(
            points_world=rng.normal(0, 0.02, (n_points, 3)).astype(np.float32),
            normals_world=(normals / np.linalg.norm(normals, axis=1, keepdims=True)).astype(
                np.float32
            ),
            colors_rgb=np.zeros((n_points, 3), dtype=np.uint8),
            features=np.ones((n_points, D), dtype=np.float16),
        ),
        mask=np.zeros((4, 4), dtype=bool),
        bbox_xyxy=(0, 0, 1, 1),
        language_feature=np.full(D, 1 / np.sqrt(D), dtype=np.float32),
        score=0.5,
        candidate_scores=[0.5],
    )


def _perception(cloud_sizes: list[int]) -> tuple[Call, list[int]]:
    """A perception that finds clouds of `cloud_sizes` points, view by view (no Zenoh
    session: only the perception steps are exercised), and the views it was asked about."""
    asked: list[int] = []

    def call(service: str, verb: str, message: PerceiveRequest) -> PerceiveReply:
        assert (service, verb) == ("perception", "perceive")
        index = int(message.observation.stamp_s)
        asked.append(index)
        return _reply(cloud_sizes[index])

    return call, asked  # type: ignore[return-value]


def _request(n_views: int) -> GraspRequest:
    views = [
        Observation(
            rgb=np.zeros((4, 4, 3), dtype=np.uint8),
            depth_m=np.ones((4, 4), dtype=np.float32),
            K=np.array([[4.0, 0, 2], [0, 4.0, 2], [0, 0, 1]]),
            T_world_camera=np.eye(4),
            stamp_s=float(index),  # which view the fake perception is asked about
        )
        for index in range(n_views)
    ]
    return GraspRequest(prompt="the plum", primitive="tripod", observations=views)


def test_a_view_with_too_few_object_points_is_skipped_for_the_next() -> None:
    needed = PlannerConfig().sampler.min_points
    call, asked = _perception([needed - 1, needed + 50])
    reply, index, skipped = first_view(_request(2), call, needed, {})
    assert index == 1 and asked == [0, 1] and len(reply.cloud.points_world) == needed + 50
    assert skipped == [
        f"view 0: the object's cloud has {needed - 1} points, fewer than the {needed} "
        "grasping needs"
    ]


def test_too_few_object_points_in_every_view_is_not_found_naming_each() -> None:
    needed = PlannerConfig().sampler.min_points
    call, _ = _perception([1, 5])
    with pytest.raises(NotFoundError, match="none of the 2 views") as raised:
        first_view(_request(2), call, needed, {})
    views = raised.value.details["views"]
    assert [v.split(":")[0] for v in views] == ["view 0", "view 1"]
    assert all(f"fewer than the {needed}" in v for v in views)


def test_fused_views_leave_out_a_view_with_too_few_points() -> None:
    needed = PlannerConfig().sampler.min_points
    call, _ = _perception([needed, 3, needed + 10])
    skipped: list[str] = []
    clouds = other_views(_request(3), 0, skipped, call, needed)
    assert [len(c.points_world) for c in clouds] == [needed + 10]
    assert skipped and skipped[0].startswith("view 1:")
