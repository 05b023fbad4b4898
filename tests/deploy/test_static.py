"""compose.yaml, compose.tls.yaml, the Dockerfile and the router configs, checked as data.

No Docker engine exists on these machines, so nothing here builds or runs a container:
the files are parsed and every promise docs/deployment.md makes about them is checked.
`load_compose`, `dockerfile_stages` and `service_environment` are also what
test_compose_equivalent.py uses to run the same environment without Docker.
"""

from __future__ import annotations

import ast
import json
import re
import shlex
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh
from lensdff.evaluator.config import TrialProtocol
from lensdff.planner.optimize import PlannerConfig
from lensdff.shared.config import ENV
from lensdff.shared.keys import SERVICES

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
            if op in (":?", "?"):
                raise ValueError(f"compose needs {name}: {arg}")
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


def load_compose(*paths: Path, shell_env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """compose.yaml (plus override files, in order) as `docker compose config` would see it."""
    merged: dict[str, Any] = {}
    for path in paths:
        document = yaml.load(path.read_text(), Loader=_ComposeLoader)  # noqa: S506 (SafeLoader)
        document = interpolate(document, shell_env or {})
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


# ---- what the code reads ------------------------------------------------------------------
def variables_the_code_reads() -> set[str]:
    """Every LENSDFF_* variable some config reads: the runtime's ENV table, the evaluator's
    trial protocol (`LENSDFF_EVAL_<FIELD>`), the planner's scalar settings
    (`LENSDFF_PLANNER_<FIELD>`, services/planner/service.py), and every literal
    `LENSDFF_...` name in shared/ and services/ code (perception's LENSDFF_VL_BACKEND,
    LENSDFF_DEVICE, ..., distill's LENSDFF_DATA_DIR, LENSDFF_DISTILL_BACKEND, ...)."""
    names = {f"LENSDFF_{name}" for name in ENV}
    names |= {"LENSDFF_EVAL_WORKERS"}
    names |= {
        f"LENSDFF_EVAL_{f.name.upper()}" for f in fields(TrialProtocol) if f.name != "buckets_s"
    }
    defaults = PlannerConfig()
    names |= {
        f"LENSDFF_PLANNER_{f.name.upper()}"
        for f in fields(PlannerConfig)
        if isinstance(getattr(defaults, f.name), (bool, int, float))
    }
    for source in [
        *REPO.joinpath("shared").rglob("*.py"),
        *REPO.joinpath("services").rglob("*.py"),
    ]:
        for node in ast.walk(ast.parse(source.read_text())):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                if re.fullmatch(r"LENSDFF_[A-Z0-9_]+", node.value):
                    names.add(node.value)
    return names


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
    assert "8000:8000" in router["ports"] and "7447:7447" in router["ports"]
    command = router["command"]
    assert command[command.index("--rest-http-port") + 1] == "8000"
    config_path = command[command.index("-c") + 1]
    mounted = {_mount_target(v): v.split(":")[0] for v in router["volumes"]}
    assert (REPO / mounted[config_path]).resolve() == ROUTER_CONFIGS[0]
    assert router["healthcheck"]["test"][0] == "CMD" and router["restart"] == "unless-stopped"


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
        assert command[:3] == ["lensdff", "health", target], name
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


def test_every_variable_compose_sets_is_read_by_the_services(
    compose: dict[str, Any], compose_tls: dict[str, Any], stages: dict[str, Stage]
) -> None:
    read = variables_the_code_reads()
    for document in (compose, compose_tls):
        for name, service in client_services(document).items():
            for variable in service["environment"]:
                assert variable in read, f"{name} sets {variable}, which no config reads"
    for target in SERVICES:
        for variable in image_environment(target, stages):
            if variable.startswith("LENSDFF_"):
                assert variable in read, f"the image sets {variable}, which no config reads"


def test_the_check_of_variables_catches_a_misspelling() -> None:
    read = variables_the_code_reads()
    assert {"LENSDFF_ZENOH_CONNECT", "LENSDFF_EVAL_HOLD_DURATION_S", "LENSDFF_HOME"} <= read
    # Each service's own settings (perception, distill, planner, evaluator).
    assert {
        "LENSDFF_VL_BACKEND",
        "LENSDFF_VL_WEIGHTS",
        "LENSDFF_DEVICE",
        "LENSDFF_SEGMENTER",
        "LENSDFF_SELECT_THRESHOLD",
        "LENSDFF_DATA_DIR",
        "LENSDFF_DISTILL_BACKEND",
        "LENSDFF_PLANNER_ITERATIONS",
        "LENSDFF_PLANNER_USE_COLLISION",
        "LENSDFF_EVAL_WORKERS",
    } <= read
    assert "LENSDFF_ZENOH_CONECT" not in read and "LENSDFF_EVAL_HOLD_S" not in read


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


def test_the_gpu_profile_runs_cuda_perception_on_a_gpu(compose: dict[str, Any]) -> None:
    gpu = [s for s in compose["services"].values() if GPU_PROFILE in s.get("profiles", [])]
    assert len(gpu) == 1
    service = gpu[0]
    assert service["build"]["target"] == "perception"
    assert service["build"]["args"]["TORCH_VARIANT"] == "cuda"
    assert service["environment"]["LENSDFF_DEVICE"] == "cuda"
    assert service["environment"]["LENSDFF_ZENOH_CONNECT"] == ROUTER_ENDPOINT
    assert compose["services"]["perception"]["build"]["args"]["TORCH_VARIANT"] == "cpu"
    devices = service["deploy"]["resources"]["reservations"]["devices"]
    assert any(d["driver"] == "nvidia" and "gpu" in d["capabilities"] for d in devices)
    assert service["image"] != compose["services"]["perception"]["image"]


# ---- the Dockerfile -------------------------------------------------------------------------
def test_images_are_slim_non_root_and_health_checked(stages: dict[str, Stage]) -> None:
    assert stages["base"].parent.startswith("python:") and stages["base"].parent.endswith("-slim")
    for target in SERVICES:
        chain = stage_chain(stages, target)
        users = [rest for s in chain for i, rest in s.instructions if i == "USER"]
        assert users and users[-1] not in ("root", "0"), target
        assert any(i == "HEALTHCHECK" for s in chain for i, _ in s.instructions), target


def test_dependencies_are_installed_before_the_source_is_copied(stages: dict[str, Stage]) -> None:
    steps = stages["base"].instructions
    order = [f"{i} {rest}" for i, rest in steps]

    def first(pattern: str) -> int:
        return next(n for n, step in enumerate(order) if re.search(pattern, step))

    assert first(r"^RUN .*torch==2\.13\.0") < first(r"^RUN .*pip install .*-r ")
    assert first(r"^COPY pyproject\.toml") < first(r"^RUN .*pip install .*-r ")
    assert first(r"^RUN .*pip install .*-r ") < first(r"^COPY (shared|services)")
    assert first(r"^COPY (shared|services)") < first(r"^RUN .*pip install .*--no-deps \.")
    assert not any(re.match(r"^COPY \. ", step) for step in order), "the whole tree busts the cache"


def test_the_torch_build_is_chosen_by_a_build_argument(stages: dict[str, Stage]) -> None:
    args = {rest.split("=")[0]: rest for i, rest in stages["base"].instructions if i == "ARG"}
    assert args["TORCH_VARIANT"] == "TORCH_VARIANT=cpu"
    assert args["TORCH_INDEX_URL"] == "TORCH_INDEX_URL="  # no default host
    install = next(
        rest for i, rest in stages["base"].instructions if i == "RUN" and "torch==" in rest
    )
    assert '--index-url "${TORCH_INDEX_URL}"' in install and "torch.version.cuda" in install


def test_open3d_system_libraries_are_installed(stages: dict[str, Stage]) -> None:
    apt = next(rest for i, rest in stages["base"].instructions if i == "RUN" and "apt-get" in rest)
    for package in ("libusb-1.0-0", "libgl1", "libegl1", "libgomp1"):
        assert package in apt.split()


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


def test_the_tls_override_makes_every_client_use_tls_and_a_password(
    compose_tls: dict[str, Any],
) -> None:
    router = compose_tls["services"][ROUTER_SERVICE]
    assert router["ports"] == ["7447:7447"], "HTTP has no authentication: not published"
    config_path = router["command"][router["command"].index("-c") + 1]
    mounts = {_mount_target(v): v.split(":")[0] for v in router["volumes"]}
    assert (REPO / mounts[config_path]).resolve() == ROUTER_CONFIGS[1]
    assert router["command"][router["command"].index("--rest-http-port") + 1].startswith(
        "127.0.0.1:"
    )
    tls = json.loads(zenoh.Config.from_file(str(ROUTER_CONFIGS[1])).get_json("transport"))
    assert tls["auth"]["usrpwd"]["dictionary_file"].startswith("/certs/")
    listen = json.loads(zenoh.Config.from_file(str(ROUTER_CONFIGS[1])).get_json("listen/endpoints"))
    assert all(endpoint.startswith("tls/") for endpoint in listen)
    for name, service in client_services(compose_tls).items():
        env = service["environment"]
        assert env["LENSDFF_ZENOH_CONNECT"] == TLS_ROUTER_ENDPOINT, name
        config_dir = str(Path(env["LENSDFF_ZENOH_CONFIG"]).parent)
        assert config_dir in {_mount_target(v) for v in service["volumes"]}, name
    assert "demo-store:/data" in compose_tls["services"]["distill"]["volumes"]
    assert compose_tls["services"]["evaluator"]["environment"]["LENSDFF_EVAL_WORKERS"]


def test_interpolation_follows_compose() -> None:
    env = {"SET": "x", "EMPTY": ""}
    assert (
        interpolate("${SET:-d}/${EMPTY:-d}/${EMPTY-d}/${UNSET-d}/${UNSET}/$$", env) == "x/d//d//$"
    )
    with pytest.raises(ValueError, match="UNSET"):
        interpolate("${UNSET:?give it}", env)
