"""Per-target pictures of the report: what perception saw and the distilled feature fields.

For each target of one method and layout, the same calls the planner's `grasp` makes are
repeated over the live stack (evaluator `observe`, perception `observe` on the view the
grasp used, distill `field` with the demo it retrieved), once with raw features (mode
`none`) and once aligned (the method's own mode), so the picture shows the fields the
optimiser worked on. One PNG per target, two rows:

- test: the view with the segmented object outlined; the raw vision features of its
  points as colours (the first three principal components, as in the paper's figure); the
  aligned field (one scalar per point) as a heat map. Points are drawn where the camera
  saw them.
- demo: the retrieved demo's fused cloud in its own colours with the palm of the demo
  grasp; its raw features in the same principal components as the test side; its aligned
  field on the same colour scale as the test's.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lensdff.app.bench import BenchmarkResult, TargetOutcome
from lensdff.app.report import picture_name
from lensdff.shared.client import Client
from lensdff.shared.errors import LensdffError
from lensdff.shared.messages import (
    CLOUD_VOXEL_M,
    DemoGetReply,
    DemoGetRequest,
    FieldReply,
    FieldRequest,
    Grasp,
    ObserveReply,
    ObserveRequest,
    PerceiveReply,
    PerceiveRequest,
    RenderReply,
    RenderRequest,
    Scene,
)
from PIL import Image
from tqdm import tqdm

log = logging.getLogger(__name__)

CROP_PAD_PX = 24  # around the segmented object's box in the test-view panels
DEMO_VIEW_ELEVATION_DEG = 25.0
DEMO_VIEW_AZIMUTH_DEG = -60.0
POINT_SIZE = 2.0


@dataclass(frozen=True)
class TargetFields:
    """Everything one target's picture shows (arrays in the world frame unless named)."""

    outcome: TargetOutcome
    perceived: PerceiveReply
    observation_rgb: np.ndarray  # (H, W, 3) uint8, the view the grasp used
    K: np.ndarray  # (3, 3)
    T_world_camera: np.ndarray  # (4, 4)
    raw: FieldReply  # mode none: raw features on both sides
    aligned: FieldReply  # the method's mode: scalars on both sides
    demo: DemoGetReply


def collect_fields(
    client: Client, scene: Scene, outcome: TargetOutcome, timeout_s: float = 120.0
) -> TargetFields:
    """Repeat the planner's perception and distill calls for one evaluated target."""
    if outcome.view_index is None or outcome.demo_id is None:
        raise ValueError(f"{outcome.target}: no view or demo recorded (error: {outcome.error})")
    views = client.request(
        "evaluator",
        "observe",
        ObserveRequest(scene=scene, view_set="test", target=outcome.target),
        timeout_s=timeout_s,
    )
    assert isinstance(views, ObserveReply)
    view = views.observations[outcome.view_index]
    perceived = client.request(
        "perception",
        "perceive",
        PerceiveRequest(observation=view, prompt=outcome.prompt, voxel_m=CLOUD_VOXEL_M),
        timeout_s=timeout_s,
    )
    assert isinstance(perceived, PerceiveReply)
    aligned_mode = "enhance" if outcome.method == "enhance" else "lensdff"
    fields = {}
    for mode in ("none", aligned_mode):
        reply = client.request(
            "distill",
            "field",
            FieldRequest(
                primitive=outcome.primitive,  # type: ignore[arg-type]
                backend=perceived.backend,
                test_views=[perceived.cloud],
                test_language_feature=perceived.language_feature,
                mode=mode,  # type: ignore[arg-type]
                demo_id=outcome.demo_id,
                voxel_m=CLOUD_VOXEL_M,
            ),
            timeout_s=timeout_s,
        )
        assert isinstance(reply, FieldReply)
        fields[mode] = reply
    demo = client.request(
        "distill", "demos/get", DemoGetRequest(demo_id=outcome.demo_id), timeout_s=timeout_s
    )
    assert isinstance(demo, DemoGetReply)
    return TargetFields(
        outcome=outcome,
        perceived=perceived,
        observation_rgb=view.rgb,
        K=view.K,
        T_world_camera=view.T_world_camera,
        raw=fields["none"],
        aligned=fields[aligned_mode],
        demo=demo,
    )


def shared_pca_colours(
    test_features: np.ndarray, demo_features: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """RGB in [0, 1] of `(N, D)` and `(M, D)` features from one 3-component PCA of both.

    One basis and one scale for both sides, so equal colours mean similar features."""
    both = np.concatenate([test_features, demo_features]).astype(np.float64)
    centred = both - both.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    projected = centred @ vt[:3].T  # (N + M, <= 3)
    if projected.shape[1] < 3:
        projected = np.pad(projected, ((0, 0), (0, 3 - projected.shape[1])))
    low, high = np.percentile(projected, 2, axis=0), np.percentile(projected, 98, axis=0)
    colours = np.clip((projected - low) / np.maximum(high - low, 1e-9), 0.0, 1.0)
    return colours[: len(test_features)], colours[len(test_features) :]


def project(points_world: np.ndarray, K: np.ndarray, T_world_camera: np.ndarray) -> np.ndarray:
    """Pixel coordinates `(N, 2)` (u right, v down) of `points_world: (N, 3)` (OpenCV)."""
    T_camera_world = np.linalg.inv(T_world_camera)
    camera = points_world @ T_camera_world[:3, :3].T + T_camera_world[:3, 3]
    uv = camera @ K.T
    return uv[:, :2] / uv[:, 2:3]


def draw_target(fields: TargetFields, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    outcome, perceived = fields.outcome, fields.perceived
    raw_test, raw_demo = fields.raw.test_field.features, fields.raw.demo_field.features
    test_rgb, demo_rgb = shared_pca_colours(raw_test, raw_demo)  # type: ignore[arg-type]
    test_scalars = fields.aligned.test_field.scalars
    demo_scalars = fields.aligned.demo_field.scalars
    assert test_scalars is not None and demo_scalars is not None
    limits = (
        float(min(test_scalars.min(), demo_scalars.min())),
        float(max(test_scalars.max(), demo_scalars.max())),
    )

    height, width = fields.observation_rgb.shape[:2]
    x0, y0, x1, y1 = perceived.bbox_xyxy
    x0, y0 = max(0, x0 - CROP_PAD_PX), max(0, y0 - CROP_PAD_PX)
    x1, y1 = min(width, x1 + CROP_PAD_PX), min(height, y1 + CROP_PAD_PX)
    test_uv = project(fields.raw.test_field.points_world, fields.K, fields.T_world_camera)

    fig = plt.figure(figsize=(12.0, 7.4), dpi=100)
    fig.suptitle(
        f'{outcome.target}: "{outcome.prompt}" ({outcome.primitive}); demo {outcome.demo_id} '
        f'("{fields.demo.demo.prompt}"), s = {fields.aligned.similarity:.2f}, '
        f"tau = {fields.aligned.tau:.2f}, {fields.aligned.branch} vectors",
        fontsize=10,
    )

    def image_axes(index: int, title: str):  # type: ignore[no-untyped-def]
        ax = fig.add_subplot(2, 3, index)
        ax.set_title(title, fontsize=9)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y1, y0)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        return ax

    ax = image_axes(1, f"test view {outcome.view_index}, segmented (score {perceived.score:.2f})")
    ax.imshow(fields.observation_rgb)
    ax.contour(perceived.mask.astype(float), levels=[0.5], colors="lime", linewidths=1.2)
    ax = image_axes(2, "test: raw vision features (PCA)")
    ax.set_facecolor("black")
    ax.scatter(test_uv[:, 0], test_uv[:, 1], c=test_rgb, s=POINT_SIZE, linewidths=0)
    ax = image_axes(3, "test: aligned field")
    ax.set_facecolor("black")
    heat = ax.scatter(
        test_uv[:, 0],
        test_uv[:, 1],
        c=test_scalars,
        s=POINT_SIZE,
        linewidths=0,
        cmap="inferno",
        vmin=limits[0],
        vmax=limits[1],
    )
    fig.colorbar(heat, ax=ax, fraction=0.046, pad=0.02)

    palm = fields.demo.grasp.T_world_palm[:3, 3]

    def cloud_axes(index: int, title: str, points: np.ndarray):  # type: ignore[no-untyped-def]
        ax = fig.add_subplot(2, 3, index, projection="3d")
        ax.set_title(title, fontsize=9)
        ax.view_init(elev=DEMO_VIEW_ELEVATION_DEG, azim=DEMO_VIEW_AZIMUTH_DEG)
        centre = points.mean(axis=0)
        half = float(np.abs(points - centre).max()) * 1.1
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_box_aspect((1, 1, 1))
        ax.set_axis_off()
        return ax

    demo_cloud = fields.demo.cloud
    ax = cloud_axes(
        4, f"demo: {fields.demo.demo.object_name}, palm of its grasp", demo_cloud.points_world
    )
    ax.scatter(*demo_cloud.points_world.T, c=demo_cloud.colors_rgb / 255.0, s=POINT_SIZE)
    ax.scatter(*palm, c="red", s=60, marker="x")
    demo_points = fields.raw.demo_field.points_world
    ax = cloud_axes(5, "demo: raw vision features (PCA)", demo_points)
    ax.scatter(*demo_points.T, c=demo_rgb, s=POINT_SIZE)
    ax = cloud_axes(6, "demo: aligned field", fields.aligned.demo_field.points_world)
    ax.scatter(
        *fields.aligned.demo_field.points_world.T,
        c=demo_scalars,
        s=POINT_SIZE,
        cmap="inferno",
        vmin=limits[0],
        vmax=limits[1],
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def field_pictures(
    client: Client,
    result: BenchmarkResult,
    out_dir: Path,
    method: str = "lensdff",
    layout: int | None = None,
) -> list[Path]:
    """A feature-field picture of each target `method` planned in `layout` (None: the
    run's first layout).

    A target whose calls fail now (a service gone, a demo deleted) is left out with a
    warning: the pictures illustrate the run, they do not decide it."""
    layout = result.picture_layout if layout is None else layout
    chosen = [
        o
        for o in result.outcomes
        if o.method == method
        and o.layout == layout
        and o.error is None
        and o.demo_id is not None
        and o.scene_seed in result.scenes
    ]
    pictures = []
    for outcome in tqdm(chosen, desc="feature-field pictures", unit="picture"):
        name = picture_name("fields", outcome.scene_seed, outcome.target)
        try:
            fields = collect_fields(client, result.scenes[outcome.scene_seed], outcome)
        except LensdffError as error:
            log.warning("no feature-field picture of %s: %s", outcome.target, error)
            continue
        pictures.append(draw_target(fields, out_dir / name))
    return pictures


def render_grasp_picture(
    client: Client,
    scene: Scene,
    target: str,
    grasp: Grasp,
    path: Path,
    width: int = 640,
    height: int = 480,
    timeout_s: float = 60.0,
) -> Path:
    """The evaluator's picture of `grasp` on `target` (fingers closed), saved as PNG."""
    reply = client.request(
        "evaluator",
        "render",
        RenderRequest(scene=scene, target=target, grasp=grasp, width=width, height=height),
        timeout_s=timeout_s,
    )
    assert isinstance(reply, RenderReply)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.asarray(reply.rgb), mode="RGB").save(path, format="PNG")
    return path


def grasp_pictures(
    client: Client,
    result: BenchmarkResult,
    out_dir: Path,
    method: str = "lensdff",
    layout: int | None = None,
) -> list[Path]:
    """A picture of each target's best grasp of `method` (fingers closed, rendered by the
    evaluator) in `layout` (None: the run's first layout)."""
    layout = result.picture_layout if layout is None else layout
    chosen = [
        o
        for o in result.outcomes
        if o.method == method
        and o.layout == layout
        and o.best_grasp
        and o.scene_seed in result.scenes
    ]
    paths = []
    for outcome in tqdm(chosen, desc="grasp pictures", unit="picture"):
        fields = dict(outcome.best_grasp)  # type: ignore[arg-type]
        for name in ("T_world_palm", "joints_pre_rad", "joints_target_rad"):
            fields[name] = np.asarray(fields[name], dtype=np.float64)
        grasp = Grasp.model_validate(fields)
        name = picture_name("grasp", outcome.scene_seed, outcome.target)
        scene = result.scenes[outcome.scene_seed]
        paths.append(
            render_grasp_picture(client, scene, outcome.target, grasp, out_dir / name, 480, 360)
        )
    return paths
