"""compose.yaml, compose.tls.yaml, the Dockerfile and the router configs, checked as data
(and scripts/setup.sh's system packages against the image's).

No Docker engine exists on these machines, so nothing here builds or runs a container:
the files are parsed and every promise docs/deployment.md makes about them is checked.
`load_compose`, `dockerfile_stages` and `service_environment` are also what
test_compose_equivalent.py uses to run the same environment without Docker.
"""

from __future__ import annotations

import ast
import copy
import functools
import importlib
import inspect
import json
import re
import shlex
import tomllib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from lensdff.distill.config import DistillSettings
from lensdff.evaluator.config import EvaluatorSettings
from lensdff.perception.config import PerceptionConfig
from lensdff.planner.config import PlannerSettings
from lensdff.shared.access import HTTP_READS
from lensdff.shared.config import (
    ENV,
    MAX_MESSAGE_SIZE_KEY,
    MESSAGE_HEADROOM_BYTES,
    RuntimeEnv,
    largest_payload_limit,
    lensdff_home,
    max_message_size,
)
from lensdff.shared.keys import DEFAULT_PREFIX, SERVICES, KeySpace
from lensdff.shared.settings import Settings
from lensdff.shared.sim.config import CACHE_ENV, CATALOGUES_ENV
from lensdff.shared.verbs import contracts

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "compose.yaml"
COMPOSE_TLS = REPO / "compose.tls.yaml"
DOCKERFILE = REPO / "docker" / "Dockerfile"
ROUTER_CONFIGS = (
    REPO / "docker" / "zenoh" / "router.json5",
    REPO / "docker" / "zenoh" / "router-tls.json5",
)
ROUTER_SERVICE = "zenoh"
ROUTER_ENDPOINT = "tcp/zenoh:7447"
TLS_ROUTER_ENDPOINT = "tls/zenoh:7447"
GPU_PROFILE = "gpu"
# What compose.yaml requires from the shell (`${VAR:?...}`), as a user sets it before any
# compose command (docs/deployment.md). Only the image build reads it and nothing here
# builds, so any value serves; this one names a host that never resolves (.invalid).
REQUIRED_SHELL_ENV = {"TORCH_INDEX_URL": "http://torch-cpu-index.invalid/simple"}


# ---- compose files as data ------------------------------------------------------------------
class _Override(list[Any]):
    """A `!override` sequence: replaces, instead of extending, the base file's list."""


class _ComposeLoader(yaml.SafeLoader):
    pass


_ComposeLoader.add_constructor(
    "!override", lambda loader, node: _Override(loader.construct_sequence(node, deep=True))
)

_INTERPOLATION = re.compile(
    r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}"
)


def interpolate(value: Any, shell_env: Mapping[str, str]) -> Any:
    """Compose's `${VAR}`, `${VAR:-default}`, `${VAR-default}`, `${VAR:?error}` over a dump."""
    if isinstance(value, str):

        def substitute(match: re.Match[str]) -> str:
            name, op, arg = match["name"], match["op"], match["arg"] or ""
            present = name in shell_env and (
                shell_env[name] != "" or not (op or "").startswith(":")
            )
            if present:
                return shell_env[name]
            if op in (":?", "?"):  # compose's own wording
                raise ValueError(f"required variable {name} is missing a value: {arg}")
            return arg if op in (":-", "-") else ""

        return _INTERPOLATION.sub(substitute, value.replace("$$", "\0")).replace("\0", "$")
    if isinstance(value, _Override):
        return _Override(interpolate(item, shell_env) for item in value)
    if isinstance(value, list):
        return [interpolate(item, shell_env) for item in value]
    if isinstance(value, dict):
        return {key: interpolate(item, shell_env) for key, item in value.items()}
    return value


def _mount_target(volume: str | dict[str, Any]) -> str:
    return volume["target"] if isinstance(volume, dict) else volume.split(":")[1]


def _merge_service(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Compose's merge of one service: maps merge, volumes by mount target, `!override` wins."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, _Override):
            merged[key] = list(value)
        elif key == "volumes" and key in merged:
            by_target = {_mount_target(v): v for v in merged[key]}
            by_target.update({_mount_target(v): v for v in value})
            merged[key] = list(by_target.values())
        elif key == "ports" and key in merged:
            merged[key] = list(merged[key]) + list(value)
        elif isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def load_compose(
    *paths: Path,
    shell_env: Mapping[str, str] | None = None,
    required_env: Mapping[str, str] = REQUIRED_SHELL_ENV,
) -> dict[str, Any]:
    """compose.yaml (plus override files, in order) as `docker compose config` would see it,
    run from a shell with `shell_env` set, over `required_env` (what the files require;
    `required_env={}` for a shell without it, where compose stops: ValueError)."""
    env = {**required_env, **(shell_env or {})}
    merged: dict[str, Any] = {}
    for path in paths:
        document = yaml.load(path.read_text(), Loader=_ComposeLoader)  # noqa: S506 (SafeLoader)
        document = interpolate(document, env)
        for section, value in document.items():
            if section == "services":
                services = merged.setdefault("services", {})
                for name, service in value.items():
                    services[name] = _merge_service(services.get(name, {}), service)
            elif not section.startswith("x-"):
                merged[section] = {**merged.get(section, {}), **(value or {})}
    return merged


def client_services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {n: s for n, s in compose["services"].items() if n != ROUTER_SERVICE}


def default_services(compose: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """What a plain `docker compose up` starts: services outside every profile."""
    return {n: s for n, s in compose["services"].items() if not s.get("profiles")}


# ---- the Dockerfile as data -----------------------------------------------------------------
@dataclass
class Stage:
    name: str
    parent: str
    instructions: list[tuple[str, str]] = field(default_factory=list)  # (INSTRUCTION, rest)


def dockerfile_stages(path: Path = DOCKERFILE) -> dict[str, Stage]:
    """Stages by name (`FROM x AS name`), each with its instructions, continuations joined."""
    text = re.sub(r"\\\n", " ", path.read_text())
    stages: dict[str, Stage] = {}
    current: Stage | None = None
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        instruction, _, rest = line.partition(" ")
        instruction = instruction.upper()
        if instruction == "FROM":
            words = rest.split()
            name = words[2] if len(words) == 3 and words[1].upper() == "AS" else words[0]
            current = stages[name] = Stage(name, words[0])
        elif current is not None:
            current.instructions.append((instruction, rest.strip()))
    return stages


def stage_chain(stages: dict[str, Stage], target: str) -> list[Stage]:
    chain = [stages[target]]
    while chain[-1].parent in stages:
        chain.append(stages[chain[-1].parent])
    return list(reversed(chain))


def image_environment(target: str, stages: dict[str, Stage] | None = None) -> dict[str, str]:
    """The ENV a container of `target` starts with (from its stage and its parents)."""
    env: dict[str, str] = {}
    for stage in stage_chain(stages or dockerfile_stages(), target):
        for instruction, rest in stage.instructions:
            if instruction == "ENV":
                for item in shlex.split(rest):
                    key, _, value = item.partition("=")
                    env[key] = value
    return env


def exec_form(rest: str) -> list[str]:
    """The JSON array of an exec-form ENTRYPOINT/CMD (shell form is refused: no signals)."""
    value = json.loads(rest)
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), rest
    return value


def stage_entrypoint(stage_list: list[Stage]) -> list[str]:
    found = [rest for s in stage_list for i, rest in s.instructions if i == "ENTRYPOINT"]
    return exec_form(found[-1])


def stage_healthcheck(stage_list: list[Stage]) -> list[str]:
    found = [rest for s in stage_list for i, rest in s.instructions if i == "HEALTHCHECK"]
    command = found[-1].split(" CMD ", 1)[1]
    return exec_form(command)


def service_environment(
    service: dict[str, Any], stages: dict[str, Stage] | None = None
) -> dict[str, str]:
    """The environment compose gives a service's container: image ENV, then `environment`."""
    env = image_environment(service["build"]["target"], stages)
    environment = service.get("environment", {})
    if isinstance(environment, list):
        environment = dict(item.split("=", 1) for item in environment)
    env.update({key: str(value) for key, value in environment.items()})
    return env


# ---- what each service reads ---------------------------------------------------------------
# The functions that build a process's settings from its environment (each takes `env=`):
# the runtime's, which every process reads (shared/config.py: the Zenoh connection and
# serving limits, and LENSDFF_HOME, the state directory of the services and of the
# `lensdff` command line, which every container runs as its health check), and each
# service's own.
RUNTIME_SETTINGS: tuple[Callable[..., Any], ...] = (RuntimeEnv, lensdff_home)
SERVICE_SETTINGS: dict[str, type[Settings]] = {  # each in services/<name>/config.py
    "perception": PerceptionConfig,
    "distill": DistillSettings,
    "planner": PlannerSettings,  # LENSDFF_PLANNER_<FIELD>
    "evaluator": EvaluatorSettings,  # LENSDFF_EVAL_<FIELD>, LENSDFF_EVAL_WORKERS
}
# The object library's variables (shared/sim/config.py: user catalogues, their V-HACD cache),
# read from the process environment by every service that loads the library.
LIBRARY_VARIABLES = frozenset({CATALOGUES_ENV, CACHE_ENV})
# Values a variable is probed with, alone: of two different ones, at least one differs
# from any default (a count of 1 or 2, a flag on or off).
PROBES = ("1", "2")


class _RecordingEnv(Mapping[str, str]):
    """An empty environment that notes every name looked up in it (get, [], in)."""

    def __init__(self) -> None:
        self.names: set[str] = set()

    def __getitem__(self, name: str) -> str:
        self.names.add(name)
        raise KeyError(name)

    def __iter__(self) -> Iterator[str]:
        return iter(())

    def __len__(self) -> int:
        return 0


def variables_read_by(settings: Callable[..., Any]) -> set[str]:
    """The variables `settings(env=...)` reads, found by running it: each name it looks up
    in an empty environment that, set alone, changes the settings built or is refused.
    A name looked up and then ignored does not count (the evaluator's
    LENSDFF_EVAL_BUCKETS_S, the planner's LENSDFF_PLANNER_<FIELD> of a nested config)."""
    if isinstance(settings, type) and issubclass(settings, Settings):
        # A settings class names its variables: one per field (lensdff.shared.settings).
        return {settings.variable(name) for name in settings.model_fields}
    looked_up = _RecordingEnv()
    default = settings(env=looked_up)
    read = set()
    for name in looked_up.names:
        for probe in PROBES:
            try:
                changed = settings(env={name: probe}) != default
            except Exception:  # noqa: BLE001 (refused: the value was parsed, so it is read)
                changed = True
            if changed:
                read.add(name)
                break
    return read


def loads_the_object_library(service: str) -> bool:
    """Whether the code of `service` (services/<name>/) imports lensdff.shared.sim."""
    for source in REPO.joinpath("services", service).rglob("*.py"):
        for node in ast.walk(ast.parse(source.read_text())):
            if isinstance(node, ast.ImportFrom):  # `from x.y import z` names x.y.z
                modules = [f"{node.module}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            else:
                continue
            if any(f"{module}.".startswith("lensdff.shared.sim.") for module in modules):
                return True
    return False


@functools.cache
def variables_service_reads(service: str) -> frozenset[str]:
    """Every variable a process of `service` (a build target) reads: the runtime's, its own,
    and the object library's where it loads the library."""
    settings = (*RUNTIME_SETTINGS, SERVICE_SETTINGS[service])
    read = frozenset().union(*map(variables_read_by, settings))
    return read | LIBRARY_VARIABLES if loads_the_object_library(service) else read


def _environment_names(service: dict[str, Any]) -> list[str]:
    environment = service.get("environment", {})
    if isinstance(environment, list):
        return [item.split("=", 1)[0] for item in environment]
    return list(environment)


def unread_variables(compose: dict[str, Any], stages: dict[str, Stage]) -> list[str]:
    """Each LENSDFF_* variable that a compose service, or the image of a service, sets and
    that the service it runs does not read (a misspelling, or another service's setting)."""
    problems = []
    for name, service in client_services(compose).items():
        target = service["build"]["target"]
        for variable in _environment_names(service):
            if variable.startswith("LENSDFF_") and variable not in variables_service_reads(target):
                problems.append(f"compose service {name} sets {variable}, which {target} ignores")
    for target in SERVICES:
        for variable in image_environment(target, stages):
            if variable.startswith("LENSDFF_") and variable not in variables_service_reads(target):
                problems.append(f"the {target} image sets {variable}, which {target} ignores")
    return problems


def console_scripts() -> set[str]:
    return set(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"])


# ---- fixtures -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    return load_compose(COMPOSE)


@pytest.fixture(scope="module")
def compose_tls() -> dict[str, Any]:
    return load_compose(COMPOSE, COMPOSE_TLS)


@pytest.fixture(scope="module")
def stages() -> dict[str, Stage]:
    return dockerfile_stages()


# ---- compose.yaml ---------------------------------------------------------------------------
def test_the_default_stack_is_the_router_and_the_four_services(compose: dict[str, Any]) -> None:
    assert set(default_services(compose)) == {ROUTER_SERVICE, *SERVICES}


def test_the_router_is_zenohd_with_rest_on_8000_and_a_health_check(compose: dict[str, Any]) -> None:
    router = compose["services"][ROUTER_SERVICE]
    assert router["image"].startswith("eclipse/zenoh:")
    assert router["ports"] == ["127.0.0.1:7447:7447", "127.0.0.1:8000:8000"]
    command = router["command"]
    assert command[command.index("--rest-http-port") + 1] == "8000"
    config_path = command[command.index("-c") + 1]
    mounted = {_mount_target(v): v.split(":")[0] for v in router["volumes"]}
    assert (REPO / mounted[config_path]).resolve() == ROUTER_CONFIGS[0]
    assert router["healthcheck"]["test"][0] == "CMD" and router["restart"] == "unless-stopped"


def test_the_default_stack_publishes_on_the_hosts_loopback_only(compose: dict[str, Any]) -> None:
    # Plain TCP and HTTP have no authentication: nothing of the default stack is reachable
    # from another host (the TLS profile is for that, docs/deployment.md).
    published = [(n, p) for n, s in compose["services"].items() for p in s.get("ports", [])]
    assert published and all(str(port).startswith("127.0.0.1:") for _, port in published)


def test_every_service_is_a_healthy_restarting_client_of_the_router(
    compose: dict[str, Any],
) -> None:
    for name, service in client_services(compose).items():
        assert service["restart"] in ("unless-stopped", "always", "on-failure"), name
        assert service["depends_on"][ROUTER_SERVICE]["condition"] == "service_healthy", name
        assert service["environment"]["LENSDFF_ZENOH_CONNECT"] == ROUTER_ENDPOINT, name
        assert service["healthcheck"]["test"][0] == "CMD", name


def test_health_checks_ask_the_service_itself(
    compose: dict[str, Any], stages: dict[str, Stage]
) -> None:
    for name, service in client_services(compose).items():
        target = service["build"]["target"]
        assert target in SERVICES, name
        command = service["healthcheck"]["test"][1:]
        assert command[:2] == ["lensdff-health", target], name
        assert stage_healthcheck(stage_chain(stages, target)) == command, name


def test_every_command_is_an_installed_console_script(
    compose: dict[str, Any], stages: dict[str, Stage]
) -> None:
    scripts = console_scripts()
    for target in SERVICES:
        chain = stage_chain(stages, target)
        assert stage_entrypoint(chain) == [f"lensdff-{target}"]
        assert stage_healthcheck(chain)[0] in scripts
        assert f"lensdff-{target}" in scripts
    for name, service in client_services(compose).items():
        assert service["healthcheck"]["test"][1] in scripts, name
        assert "entrypoint" not in service and "command" not in service, name


def test_every_variable_compose_sets_is_read_by_its_service(
    compose: dict[str, Any], compose_tls: dict[str, Any], stages: dict[str, Stage]
) -> None:
    assert unread_variables(compose, stages) == []
    assert unread_variables(compose_tls, stages) == []


def test_the_check_of_variables_is_per_service(
    compose: dict[str, Any], stages: dict[str, Stage]
) -> None:
    # Perception's device on the planner, a misspelling on the evaluator: both refused.
    changed = copy.deepcopy(compose)
    changed["services"]["planner"]["environment"]["LENSDFF_DEVICE"] = "cuda"
    changed["services"]["evaluator"]["environment"]["LENSDFF_EVAL_HOLD_S"] = "2"
    assert unread_variables(changed, stages) == [
        "compose service planner sets LENSDFF_DEVICE, which planner ignores",
        "compose service evaluator sets LENSDFF_EVAL_HOLD_S, which evaluator ignores",
    ]
    # The same variable where it belongs passes: the gpu profile's perception sets it.
    assert compose["services"]["perception-gpu"]["environment"]["LENSDFF_DEVICE"] == "cuda"
    # And in the image: a stage's ENV counts for that stage's service only.
    changed_stages = copy.deepcopy(stages)
    changed_stages["planner"].instructions.append(("ENV", "LENSDFF_DISTILL_BACKEND=embedded"))
    assert unread_variables(compose, changed_stages) == [
        "the planner image sets LENSDFF_DISTILL_BACKEND, which planner ignores"
    ]


def test_each_service_reads_the_runtimes_variables_and_its_own() -> None:
    runtime = {f"LENSDFF_{name}" for name in ENV} | {"LENSDFF_HOME"}
    assert set().union(*map(variables_read_by, RUNTIME_SETTINGS)) == runtime
    # The object library's variables: perception and the evaluator load the library.
    assert {name for name in SERVICES if LIBRARY_VARIABLES <= variables_service_reads(name)} == {
        "perception",
        "evaluator",
    }
    own = {name: variables_service_reads(name) - runtime - LIBRARY_VARIABLES for name in SERVICES}
    assert {
        "LENSDFF_VL_BACKEND",
        "LENSDFF_VL_WEIGHTS",
        "LENSDFF_DEVICE",
        "LENSDFF_SEGMENTER",
        "LENSDFF_SELECT_THRESHOLD",
        "LENSDFF_CATEGORY_CHECK",
    } == own["perception"]
    assert {"LENSDFF_DATA_DIR", "LENSDFF_DISTILL_BACKEND", "LENSDFF_DISTILL_RETRIEVAL"} == own[
        "distill"
    ]  # and LENSDFF_HOME, the runtime's, for the default data folder
    assert {"LENSDFF_PLANNER_ITERATIONS", "LENSDFF_PLANNER_USE_COLLISION"} <= own["planner"]
    assert all(name.startswith("LENSDFF_PLANNER_") for name in own["planner"])
    assert "LENSDFF_PLANNER_FEATURES" not in own["planner"]  # a nested config: ignored
    assert {"LENSDFF_EVAL_WORKERS", "LENSDFF_EVAL_HOLD_DURATION_S"} <= own["evaluator"]
    assert all(name.startswith("LENSDFF_EVAL_") for name in own["evaluator"])
    assert "LENSDFF_EVAL_BUCKETS_S" not in own["evaluator"]  # looked up, then ignored
    # Each of these is the one settings class of the service's config.py, which its
    # service.py builds its settings from.
    for name, settings in SERVICE_SETTINGS.items():
        assert settings.__module__ == f"lensdff.{name}.config", name
        source = inspect.getsource(importlib.import_module(f"lensdff.{name}.service"))
        assert f"from lensdff.{name}.config import" in source, name
    runtime_source = inspect.getsource(importlib.import_module("lensdff.shared.runtime"))
    assert "runtime_settings(" in runtime_source


def test_the_demo_store_is_on_a_named_volume(
    compose: dict[str, Any], stages: dict[str, Stage]
) -> None:
    distill = compose["services"]["distill"]
    home = service_environment(distill, stages)["LENSDFF_HOME"]
    named = {v.split(":")[0]: v.split(":")[1] for v in distill["volumes"] if not v.startswith(".")}
    assert home in named.values()
    volume = next(source for source, target in named.items() if target == home)
    assert volume in compose["volumes"]
    # A fresh named volume takes the ownership of the image's directory: it must be the
    # service user's, or the store cannot write.
    base = [rest for i, rest in stages["base"].instructions if i == "RUN"]
    assert any(f"mkdir -p {home}" in run and f"chown lensdff:lensdff {home}" in run for run in base)


def test_the_gpu_profile_runs_cuda_perception_and_planner_on_a_gpu(compose: dict[str, Any]) -> None:
    gpu = {
        name: s for name, s in compose["services"].items() if GPU_PROFILE in s.get("profiles", [])
    }
    assert set(gpu) == {"perception-gpu", "planner-gpu"}
    devices_of = {"perception": "LENSDFF_DEVICE", "planner": "LENSDFF_PLANNER_DEVICE"}
    for name, service in gpu.items():
        target = name.removesuffix("-gpu")
        assert service["build"]["target"] == target
        assert service["build"]["args"]["TORCH_VARIANT"] == "cuda"
        assert service["environment"][devices_of[target]] == "cuda"
        assert service["environment"]["LENSDFF_ZENOH_CONNECT"] == ROUTER_ENDPOINT
        assert compose["services"][target]["build"]["args"]["TORCH_VARIANT"] == "cpu"
        devices = service["deploy"]["resources"]["reservations"]["devices"]
        assert any(d["driver"] == "nvidia" and "gpu" in d["capabilities"] for d in devices)
        assert service["image"] != compose["services"][target]["image"]


# ---- the Dockerfile -------------------------------------------------------------------------
def test_images_are_slim_non_root_and_health_checked(stages: dict[str, Stage]) -> None:
    assert stages["base"].parent.startswith("python:") and stages["base"].parent.endswith("-slim")
    for target in SERVICES:
        chain = stage_chain(stages, target)
        users = [rest for s in chain for i, rest in s.instructions if i == "USER"]
        assert users and users[-1] not in ("root", "0"), target
        assert any(i == "HEALTHCHECK" for s in chain for i, _ in s.instructions), target


def test_dependencies_are_installed_before_the_source_is_copied(stages: dict[str, Stage]) -> None:
    for target in SERVICES:
        order = [
            f"{i} {rest}" for stage in stage_chain(stages, target) for i, rest in stage.instructions
        ]

        def first(pattern: str, order: list[str] = order) -> int:
            return next(n for n, step in enumerate(order) if re.search(pattern, step))

        shared = first(r"^RUN .*requirements\.py > ")
        own = first(rf"^RUN .*requirements\.py {target} > ")
        assert first(r"^RUN .*torch==2\.13\.0") < shared, target
        assert first(r"^COPY pyproject\.toml") < shared < own, target
        assert (
            own < first(r"^COPY (shared|services)") < first(r"^RUN .*pip install .*--no-deps \.")
        ), target
        assert not any(re.match(r"^COPY \. ", step) for step in order), (
            "the whole tree busts the cache"
        )


def test_each_image_installs_only_its_own_extra(stages: dict[str, Stage]) -> None:
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    for target in SERVICES:
        assert target in extras, f"pyproject.toml has no extra for {target}"
        installed = [
            re.search(r"requirements\.py ?([a-z]*) >", rest)
            for stage in stage_chain(stages, target)
            for i, rest in stage.instructions
            if i == "RUN"
        ]
        assert sorted(m.group(1) for m in installed if m) == sorted(["", target]), target


def test_the_torch_build_is_chosen_by_a_build_argument(stages: dict[str, Stage]) -> None:
    args = {rest.split("=")[0]: rest for i, rest in stages["base"].instructions if i == "ARG"}
    assert args["TORCH_VARIANT"] == "TORCH_VARIANT=cpu"
    # No default host: empty means pip's default index, which compose refuses for the CPU
    # images (next test).
    assert args["TORCH_INDEX_URL"] == "TORCH_INDEX_URL="
    install = next(
        rest for i, rest in stages["base"].instructions if i == "RUN" and "torch==" in rest
    )
    assert '--index-url "${TORCH_INDEX_URL}"' in install and "torch.version.cuda" in install


def test_compose_refuses_to_build_cpu_images_without_a_torch_index() -> None:
    # pip's default index serves a CUDA torch on x86_64 Linux, which the CPU images' variant
    # check refuses only after the download: compose stops at once instead, for any command
    # (it interpolates the whole file), naming the docs.
    for shell_env in ({}, {"TORCH_INDEX_URL": ""}):
        for files in ((COMPOSE,), (COMPOSE, COMPOSE_TLS)):
            with pytest.raises(ValueError, match=r"TORCH_INDEX_URL .*docs/deployment\.md"):
                load_compose(*files, shell_env=shell_env, required_env={})
    index = "http://mirror.invalid/cpu"
    compose = load_compose(COMPOSE, shell_env={"TORCH_INDEX_URL": index}, required_env={})
    cpu = client_services(compose)
    gpu = cpu.pop("perception-gpu")["build"]["args"]
    assert cpu.pop("planner-gpu")["build"]["args"] == gpu
    assert set(cpu) == set(SERVICES)
    for name, service in cpu.items():
        assert service["build"]["args"] == {"TORCH_VARIANT": "cpu", "TORCH_INDEX_URL": index}, name
    # The gpu profile's index may stay empty: pip's default index serves a CUDA build there,
    # which its variant check accepts; a required one would stop CPU-only commands too.
    assert gpu == {"TORCH_VARIANT": "cuda", "TORCH_INDEX_URL": ""}
    with_cuda = load_compose(
        COMPOSE, shell_env={"TORCH_INDEX_URL": index, "TORCH_CUDA_INDEX_URL": "cu"}, required_env={}
    )
    assert with_cuda["services"]["perception-gpu"]["build"]["args"]["TORCH_INDEX_URL"] == "cu"


def apt_packages(stages: dict[str, Stage]) -> set[str]:
    """The packages the image's `apt-get install` names."""
    apt = next(rest for i, rest in stages["base"].instructions if i == "RUN" and "apt-get" in rest)
    install = next(step for step in apt.split("&&") if "apt-get install" in step)
    words = install.split()
    return {w for w in words[words.index("install") + 1 :] if not w.startswith("-")}


def test_open3d_system_libraries_are_installed(stages: dict[str, Stage]) -> None:
    assert {"libusb-1.0-0", "libgl1", "libegl1", "libudev1", "libgomp1"} <= apt_packages(stages)


def test_setup_checks_for_the_images_system_libraries(stages: dict[str, Stage]) -> None:
    # scripts/setup.sh installs on a host what the image installs (libx11-6, which open3d
    # links too, named there; the image gets it with libgl1).
    setup = (REPO / "scripts" / "setup.sh").read_text()
    listed = re.search(r"^system_debs=\(([^)]*)\)", setup, re.MULTILINE)
    assert listed, "scripts/setup.sh lists its Debian packages in system_debs=(...)"
    assert set(listed[1].split()) == apt_packages(stages) | {"libx11-6"}


def test_no_package_registry_host_is_named() -> None:
    for path in (DOCKERFILE, COMPOSE, COMPOSE_TLS):
        text = path.read_text()
        assert not re.search(r"https?://(?!127\.0\.0\.1|localhost)", text), path


def test_dockerignore_keeps_secrets_and_the_venv_out() -> None:
    ignored = (REPO / ".dockerignore").read_text().split()
    assert {".git", ".venv", "docker/zenoh/certs"} <= set(ignored)


# ---- router configs and TLS -----------------------------------------------------------------
@pytest.mark.parametrize("path", ROUTER_CONFIGS, ids=lambda p: p.name)
def test_router_configs_parse_with_zenoh_itself(path: Path) -> None:
    # zenoh's parser refuses unknown keys, so a misspelt option fails here, not at deploy time.
    config = zenoh.Config.from_file(str(path))
    assert json.loads(config.get_json("mode")) == "router"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("adminspace/enabled")) is True
    # Shared memory off (zenoh's default is on): see router.json5 and docs/deployment.md.
    assert json.loads(config.get_json("transport/shared_memory/enabled")) is False


def test_router_configs_cap_a_message_at_the_largest_verb_limit() -> None:
    # One number: shared/config.py's, from the verbs' limits; zenoh's default is 1 GiB.
    assert max_message_size() == largest_payload_limit() + MESSAGE_HEADROOM_BYTES
    assert largest_payload_limit() == max(
        c.max_payload_bytes for s in SERVICES for c in contracts(s).values()
    )
    for path in ROUTER_CONFIGS:
        config = zenoh.Config.from_file(str(path))
        assert json.loads(config.get_json(MAX_MESSAGE_SIZE_KEY)) == max_message_size(), path


def test_the_tls_override_gives_every_service_its_own_identity(
    compose_tls: dict[str, Any],
) -> None:
    router = compose_tls["services"][ROUTER_SERVICE]
    assert router["ports"] == ["7447:7447"], "HTTP has no authentication: not published"
    config_path = router["command"][router["command"].index("-c") + 1]
    mounts = {_mount_target(v): v.split(":")[0] for v in router["volumes"]}
    assert (REPO / mounts[config_path]).resolve() == ROUTER_CONFIGS[1]
    assert mounts["/certs/router"] == "./docker/zenoh/certs/router-zenoh"
    assert router["command"][router["command"].index("--rest-http-port") + 1].startswith(
        "127.0.0.1:"
    )
    config = zenoh.Config.from_file(str(ROUTER_CONFIGS[1]))
    tls = json.loads(config.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True and tls["root_ca_certificate"] == "/certs/router/ca.pem"
    listen = json.loads(config.get_json("listen/endpoints"))
    assert listen and all(endpoint.startswith("tls/") for endpoint in listen)
    for name, service in client_services(compose_tls).items():
        identity = service["build"]["target"]  # perception-gpu is perception, ...
        env = service["environment"]
        assert env["LENSDFF_ZENOH_CONNECT"] == TLS_ROUTER_ENDPOINT, name
        assert env["LENSDFF_ZENOH_CONFIG"] == f"/certs/{identity}/client.json5", name
        certs = [v for v in service["volumes"] if _mount_target(v).startswith("/certs")]
        # Its own identity folder only, read-only: no other service's key in the container.
        assert certs == [f"./docker/zenoh/certs/{identity}:/certs/{identity}:ro"], name
    assert "demo-store:/data" in compose_tls["services"]["distill"]["volumes"]
    assert compose_tls["services"]["evaluator"]["environment"]["LENSDFF_EVAL_WORKERS"]


def _acl() -> tuple[dict[str, dict[str, Any]], dict[str, set[str]]]:
    """router-tls.json5's rules by id, and each CN's rule ids."""
    acl = json.loads(zenoh.Config.from_file(str(ROUTER_CONFIGS[1])).get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {rule["id"]: rule for rule in acl["rules"]}
    assert all(rule["permission"] == "allow" for rule in rules.values())
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    granted: dict[str, set[str]] = {}
    for policy in acl["policies"]:
        for subject in policy["subjects"]:
            for cn in subjects[subject]:
                granted.setdefault(cn, set()).update(policy["rules"])
    return rules, granted


def _allowed(rules: dict[str, dict[str, Any]], ids: set[str], message: str, flow: str) -> set[str]:
    return {
        key
        for i in ids
        if message in rules[i]["messages"] and flow in rules[i]["flows"]
        for key in rules[i]["key_exprs"]
    }


def test_the_tls_router_lets_each_service_serve_its_own_keys_only() -> None:
    rules, granted = _acl()
    prefix = DEFAULT_PREFIX
    for service in SERVICES:
        ids = granted[f"lensdff-{service}"]
        assert _allowed(rules, ids, "declare_queryable", "ingress") == {f"{prefix}/{service}/**"}
        assert _allowed(rules, ids, "reply", "ingress") == {f"{prefix}/{service}/**"}
        assert _allowed(rules, ids, "liveliness_token", "ingress") == {
            KeySpace(prefix).liveliness(service, "*")
        }
        assert _allowed(rules, ids, "query", "ingress") == {f"{prefix}/**"}  # it calls others
        for message in ("put", "delete", "declare_subscriber"):
            assert not _allowed(rules, ids, message, "ingress"), (service, message)
    # A client only queries: no queryable, no reply of its own, no token, nothing published.
    for cn in ("lensdff-client", "lensdff-reader"):
        for message in ("declare_queryable", "reply", "liveliness_token", "put", "delete"):
            assert not _allowed(rules, granted[cn], message, "ingress"), (cn, message)
    assert _allowed(rules, granted["lensdff-client"], "query", "ingress") == {f"{prefix}/**"}
    # The read-only client queries exactly the verbs a request without the client's
    # attachment (HTTP) may call, whatever the request says (shared/access.py).
    reads = {
        f"{prefix}/{'*' if service == '*' else service}/{verb}"
        for service, verbs in HTTP_READS.items()
        for verb in verbs
    }
    assert _allowed(rules, granted["lensdff-reader"], "query", "ingress") == reads
    # Routers trust each other for the stack's keys (each checks its own sessions).
    assert _allowed(rules, granted["lensdff-router"], "declare_queryable", "ingress") == {
        f"{prefix}/**"
    }


def test_interpolation_follows_compose() -> None:
    env = {"SET": "x", "EMPTY": ""}
    assert (
        interpolate("${SET:-d}/${EMPTY:-d}/${EMPTY-d}/${UNSET-d}/${UNSET}/$$", env) == "x/d//d//$"
    )
    # Required: `:?` refuses unset and empty, `?` unset only; a set value passes through.
    assert interpolate("${SET:?give it, see a.md}/${SET?m}/${EMPTY?m}", env) == "x/x/"
    for text, name in (("${UNSET:?give it}", "UNSET"), ("${EMPTY:?give it}", "EMPTY")):
        message = f"^required variable {name} is missing a value: give it$"
        with pytest.raises(ValueError, match=message):
            interpolate(text, env)
    with pytest.raises(ValueError, match="UNSET"):
        interpolate("${UNSET?give it}", env)
