"""Command-line jobs on demos and grasps: `lensdff demo ...`, `lensdff grasp`.

Folder format of `lensdff demo add` (docs/demos.md):

    my-demo/
      demo.json        {"object_name", "prompt", "primitive", "grasp": {...}}
      view_0/rgb.png   8-bit RGB, H x W
      view_0/depth.npy float32 metres (H, W)   (or depth.png: uint16 millimetres)
      view_0/camera.json {"K": 3x3, "T_world_camera": 4x4}
      view_1/ ...

`grasp` is either {"T_world_palm": 4x4, "joints_pre_rad": [15], "joints_target_rad": [15]}
or {"vector": [24]} (15 joints + translation + 6D rotation, `lensdff.shared.hand.grasp`),
with an optional "joints_pre_rad" (default: the primitive's open pre-shape).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from lensdff.app.record import (
    RecordSettings,
    perceive_each,
    record_demo,
    scene_of,
)
from lensdff.app.tools import DEMO_STORE_TOOL, run_offline_tool
from lensdff.shared.client import Client
from lensdff.shared.config import runtime_settings
from lensdff.shared.errors import BadRequestError
from lensdff.shared.messages import (
    PRIMITIVES,
    RETRIEVAL_RULES,
    DemoAddReply,
    DemoAddRequest,
    DemoDeleteReply,
    DemoDeleteRequest,
    DemoList,
    DemoListRequest,
    EvaluateReply,
    EvaluateRequest,
    Grasp,
    GraspReply,
    GraspRequest,
    Observation,
    ObserveReply,
    ObserveRequest,
    PerceiveReply,
    Primitive,
    Scene,
)

MAX_VIEWS = 32


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise BadRequestError(f"{path} is missing") from None
    except json.JSONDecodeError as error:
        raise BadRequestError(f"{path} is not valid JSON: {error}") from None


def read_view(folder: Path) -> Observation:
    from PIL import Image

    camera = _json(folder / "camera.json")
    try:
        rgb = np.asarray(Image.open(folder / "rgb.png").convert("RGB"), dtype=np.uint8)
    except (OSError, ValueError) as error:
        raise BadRequestError(f"{folder / 'rgb.png'}: not a readable image ({error})") from None
    if (folder / "depth.npy").exists():
        depth = np.load(folder / "depth.npy", allow_pickle=False)
        if depth.dtype != np.float32:
            raise BadRequestError(
                f"{folder / 'depth.npy'}: expected float32 metres, got {depth.dtype}"
            )
    elif (folder / "depth.png").exists():
        raw = np.asarray(Image.open(folder / "depth.png"))
        if raw.dtype != np.uint16:
            raise BadRequestError(
                f"{folder / 'depth.png'}: expected 16-bit millimetres, got {raw.dtype}"
            )
        depth = raw.astype(np.float32) / 1000.0
    else:
        raise BadRequestError(f"{folder} has neither depth.npy nor depth.png")
    try:
        return Observation(
            rgb=rgb,
            depth_m=np.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0),
            K=np.asarray(camera["K"], dtype=np.float64),
            T_world_camera=np.asarray(camera["T_world_camera"], dtype=np.float64),
        )
    except (KeyError, ValueError) as error:
        raise BadRequestError(f"{folder}: {error}") from None


def read_grasp(spec: dict[str, Any], primitive: Primitive) -> Grasp:
    from lensdff.shared.hand.grasp import pose_from_grasp_np
    from lensdff.shared.hand.primitives import open_joints

    try:
        if "vector" in spec:
            joints, T = pose_from_grasp_np(np.asarray(spec["vector"], dtype=np.float64))
        else:
            joints = np.asarray(spec["joints_target_rad"], dtype=np.float64)
            T = np.asarray(spec["T_world_palm"], dtype=np.float64)
        pre = np.asarray(spec.get("joints_pre_rad", open_joints(primitive)), dtype=np.float64)
        return Grasp(
            primitive=primitive,
            T_world_palm=T,
            joints_pre_rad=pre,
            joints_target_rad=joints,
        )
    except (KeyError, ValueError, TypeError) as error:
        raise BadRequestError(f"demo.json grasp: {error}") from None


def demo_add(client: Client, folder: Path, timeout_s: float) -> DemoAddReply:
    meta = _json(folder / "demo.json")
    for key in ("object_name", "prompt", "primitive", "grasp"):
        if key not in meta:
            raise BadRequestError(f"{folder / 'demo.json'} lacks {key!r}")
    if meta["primitive"] not in PRIMITIVES:
        raise BadRequestError(f"unknown primitive {meta['primitive']!r}; one of {PRIMITIVES}")
    views = sorted(p for p in folder.iterdir() if p.is_dir() and p.name.startswith("view_"))
    if not views or len(views) > MAX_VIEWS:
        raise BadRequestError(f"{folder} needs 1-{MAX_VIEWS} view_* folders, has {len(views)}")

    def show(index: int, reply: PerceiveReply | None, problem: str) -> None:
        name = views[index].name
        if reply is None:
            print(f"{name}: skipped ({problem})")
        else:
            print(f"{name}: {len(reply.cloud.points_world)} points, score {reply.score:.3f}")

    perceived = perceive_each(
        client, [read_view(v) for v in views], meta["prompt"], timeout_s=timeout_s, report=show
    )
    added = client.request(
        "distill",
        "demos/add",
        DemoAddRequest(
            object_name=meta["object_name"],
            prompt=meta["prompt"],
            primitive=meta["primitive"],
            backend=perceived[0].backend,
            language_feature=perceived[0].language_feature,
            views=[p.cloud for p in perceived],
            grasp=read_grasp(meta["grasp"], meta["primitive"]),
        ),
        timeout_s=timeout_s,
    )
    assert isinstance(added, DemoAddReply)
    return added


def add_demo_arguments(
    demo: argparse.ArgumentParser, parents: list[argparse.ArgumentParser]
) -> None:
    sub = demo.add_subparsers(dest="demo_command", required=True)
    add = sub.add_parser(
        "add", parents=parents, help="add a demo from a folder of RGB-D views (docs/demos.md)"
    )
    add.add_argument("folder", type=Path)
    record = sub.add_parser(
        "record", parents=parents, help="record a demo in simulation (sampler + evaluator)"
    )
    record.add_argument("--object", required=True, help="object library name, e.g. mug")
    record.add_argument("--primitive", required=True, choices=PRIMITIVES)
    record.add_argument("--prompt", default=None, help='default: "a <object>"')
    record.add_argument("--scene-seed", type=int, default=1000)
    record.add_argument("--rounds", type=int, default=RecordSettings.max_rounds)
    defaults = sub.add_parser(
        "defaults",
        parents=parents,
        help="record the default demo set (docs/benchmark.md) that the store lacks",
    )
    defaults.add_argument(
        "--retry-demos",
        action="store_true",
        help="search again the demo specs that found no holding grasp before",
    )
    lst = sub.add_parser("list", parents=parents, help="stored demos")
    lst.add_argument("--primitive", choices=PRIMITIVES, default=None)
    lst.add_argument("--object", default=None)
    delete = sub.add_parser("delete", parents=parents, help="remove a demo")
    delete.add_argument("demo_id")
    for name, text in (("export", "write demos to one file"), ("import", "read an export file")):
        p = sub.add_parser(name, help=f"{text} (on the store folder, no service needed)")
        p.add_argument("path", type=Path)
        p.add_argument("--data-dir", type=Path, default=None, help="default: the service's")
        if name == "export":
            p.add_argument("--ids", default=None, help="comma-separated demo ids (default all)")
    for p in sub.choices.values():
        p.add_argument("--timeout-s", type=float, default=120.0)


def demo_main(args: argparse.Namespace) -> int:
    if args.demo_command in ("export", "import"):
        # On the store folder, no service needed: distill's own offline tool does it.
        argv = [args.demo_command, str(args.path)]
        if args.data_dir is not None:
            argv += ["--data-dir", str(args.data_dir)]
        if args.demo_command == "export" and args.ids:
            argv += ["--ids", args.ids]
        return run_offline_tool(DEMO_STORE_TOOL, argv, relay_output=True)
    with Client.connect(runtime_settings(args, connect_timeout_s=5.0)) as client:
        if args.demo_command == "add":
            added = demo_add(client, args.folder, args.timeout_s)
            print(f"added {added.demo.demo_id}")
        elif args.demo_command == "record":
            scene = scene_of(client, args.scene_seed, [args.object])
            name = scene.objects[0].name
            summary = record_demo(
                client,
                scene,
                name,
                args.primitive,
                args.prompt or f"a {name}",
                settings=RecordSettings(max_rounds=args.rounds),
                progress=print,
            )
            print(f"recorded {summary.demo_id}")
        elif args.demo_command == "defaults":
            from lensdff.app.main_job import ensure_demos

            # The cache of `lensdff run --full`: what is stored, and the specs that found
            # no holding grasp before, are not searched again.
            for note in ensure_demos(client, full=True, retry_failed=args.retry_demos):
                print(note)
        elif args.demo_command == "list":
            listed = client.request(
                "distill",
                "demos/list",
                DemoListRequest(primitive=args.primitive, object_name=args.object),
                timeout_s=args.timeout_s,
            )
            assert isinstance(listed, DemoList)
            print(
                f"{'demo id':<40} {'object':<16} {'primitive':<12} {'points':>7} "
                f"{'validated':>9}  prompt"
            )
            for d in listed.demos:
                tally = (
                    f"{d.validation_held}/{d.validation_grasps}"
                    if d.validation_grasps is not None
                    else ""
                )
                print(
                    f"{d.demo_id:<40} {d.object_name:<16} {d.primitive:<12} "
                    f"{d.num_points if d.num_points is not None else '':>7} {tally:>9}  {d.prompt}"
                )
        elif args.demo_command == "delete":
            deleted = client.request(
                "distill",
                "demos/delete",
                DemoDeleteRequest(demo_id=args.demo_id),
                timeout_s=args.timeout_s,
            )
            assert isinstance(deleted, DemoDeleteReply)
            print(f"deleted {deleted.demo_id}")
    return 0


def add_grasp_arguments(grasp: argparse.ArgumentParser) -> None:
    grasp.add_argument("--scene", required=True, help="scene seed, or a Scene JSON file")
    grasp.add_argument("--objects", default=None, help="comma-separated objects (with a seed)")
    grasp.add_argument("--target", default=None, help="the object to grasp (default: first)")
    grasp.add_argument("--prompt", required=True)
    grasp.add_argument("--primitive", required=True, choices=PRIMITIVES)
    grasp.add_argument(
        "--alignment",
        default="lensdff",
        choices=("none", "enhance", "lensdff"),
        help="feature alignment mode (the ablations)",
    )
    grasp.add_argument("--num-grasps", type=int, default=10)
    grasp.add_argument(
        "--retrieval",
        choices=RETRIEVAL_RULES,
        default=None,
        help="how distill picks the demo (default: the service's, validated)",
    )
    grasp.add_argument("--demo-id", default=None, help="use this demo instead of retrieval")
    grasp.add_argument("--evaluate", action="store_true", help="run the grasps in the evaluator")
    grasp.add_argument("--render", type=Path, default=None, help="draw the best grasp (PNG)")
    grasp.add_argument("--timeout-s", type=float, default=300.0)


def _scene(client: Client, args: argparse.Namespace) -> Scene:
    if Path(args.scene).is_file():
        try:
            return Scene.model_validate_json(Path(args.scene).read_text())
        except ValueError as error:
            raise BadRequestError(f"{args.scene}: not a Scene ({error})") from None
    try:
        seed = int(args.scene)
    except ValueError:
        raise BadRequestError(f"--scene {args.scene!r} is neither a seed nor a file") from None
    objects = [o.strip() for o in args.objects.split(",")] if args.objects else None
    return scene_of(client, seed, objects)


def grasp_main(args: argparse.Namespace) -> int:
    with Client.connect(runtime_settings(args, connect_timeout_s=5.0)) as client:
        scene = _scene(client, args)
        target = args.target or scene.objects[0].name
        views = client.request(
            "evaluator",
            "observe",
            ObserveRequest(scene=scene, view_set="test", target=target),
            timeout_s=args.timeout_s,
        )
        assert isinstance(views, ObserveReply)
        started = time.perf_counter()
        reply = client.request(
            "planner",
            "grasp",
            GraspRequest(
                prompt=args.prompt,
                primitive=args.primitive,
                observations=views.observations,
                num_grasps=args.num_grasps,
                mode=args.alignment,
                table_z_m=scene.table_height_m,
                retrieval=args.retrieval,
                demo_id=args.demo_id,
            ),
            timeout_s=args.timeout_s,
        )
        assert isinstance(reply, GraspReply)
        round_trip = time.perf_counter() - started
        print(
            f"scene {scene.scene_id}: {', '.join(o.name for o in scene.objects)}; target {target}; "
            f"view {reply.view_index}; demo {reply.demo_id}; s = {reply.similarity}"
        )
        print("stages: " + ", ".join(f"{k} {v:.3f} s" for k, v in reply.timings_s.items()))
        transport = reply.timings_s.get("transport", 0.0) + max(
            0.0, round_trip - reply.timings_s.get("total", round_trip)
        )
        print(
            f"round trip {round_trip:.3f} s; transport {transport:.3f} s (this call and the "
            "planner's calls, beyond the services' own time)"
        )
        results = None
        if args.evaluate:
            evaluated = client.request(
                "evaluator",
                "evaluate",
                EvaluateRequest(scene=scene, target=target, grasps=reply.grasps),
                timeout_s=args.timeout_s,
            )
            assert isinstance(evaluated, EvaluateReply)
            results = evaluated.results
        for rank, grasp in enumerate(reply.grasps):
            t = grasp.T_world_palm[:3, 3]
            line = (
                f"#{rank}: energy {grasp.energy:.4f} palm at ({t[0]:.3f}, {t[1]:.3f}, {t[2]:.3f})"
            )
            if results is not None:
                line += f"  held {results[rank].held_s:.2f} s"
            print(line)
        if args.render is not None and reply.grasps:
            from lensdff.app.figures import render_grasp_picture

            render_grasp_picture(client, scene, target, reply.grasps[0], args.render)
            print(f"wrote {args.render}")
    return 0
