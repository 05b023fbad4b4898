"""The local stack: an embedded Zenoh router and the four services as separate OS processes.

`lensdff stack up` / `stack down` use it, and so does the integration-test fixture, so
the tests run exactly what a user runs. Each process logs to `<run_dir>/<name>.log`; the
state file `<run_dir>/stack.json` lets a later command find and stop them.

A service may run as several instances (`instances={"evaluator": 2}`), which share its
requests (`lensdff.shared.client`): the first is named after the service, the others
`<service>-2`, `<service>-3`, ..., each a process with its own log and record.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import psutil
from lensdff.shared.client import Client
from lensdff.shared.config import (
    DEFAULT_ROUTER_PORT,
    RuntimeSettings,
    ZenohSettings,
    lensdff_home,
)
from lensdff.shared.errors import LensdffError, UnavailableError
from lensdff.shared.keys import DEFAULT_PREFIX, SERVICES
from lensdff.shared.messages import Health

log = logging.getLogger(__name__)

STATE_FILE = "stack.json"
ROUTER = "router"


def default_run_dir() -> Path:
    return lensdff_home() / "stack"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def port_in_use(port: int) -> bool:
    """Whether something already listens on loopback `port` (another stack's router?).

    SO_REUSEADDR, as the router's own listener sets it: connections of a router that
    just stopped linger in TIME_WAIT and must not count as a port in use."""
    with socket.socket() as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(("127.0.0.1", port))
        except OSError:
            return True
    return False


def service_of(name: str) -> str:
    """The service a process of the stack runs: "evaluator-2" -> "evaluator"."""
    service, _, number = name.rpartition("-")
    return service if service in SERVICES and number.isdigit() else name


def instance_names(service: str, count: int) -> list[str]:
    """The process names of `count` instances of `service`."""
    if count < 1:
        raise ValueError(f"a stack runs at least one instance of {service}, not {count}")
    return [service] + [f"{service}-{number}" for number in range(2, count + 1)]


def _command(name: str, endpoint: str) -> list[str]:
    if name == ROUTER:
        return [sys.executable, "-m", "lensdff.app.router", "--listen", endpoint]
    return [sys.executable, "-m", f"lensdff.{service_of(name)}.service"]


@dataclass
class StackProcess:
    name: str
    pid: int
    started_at: float  # psutil create_time, so a reused pid is never mistaken for ours
    log_path: str

    def alive(self) -> bool:
        try:
            process = psutil.Process(self.pid)
            return (
                abs(process.create_time() - self.started_at) < 1.0
                and process.status() != psutil.STATUS_ZOMBIE
            )
        except psutil.NoSuchProcess:
            return False


@dataclass
class LocalStack:
    run_dir: Path
    port: int = DEFAULT_ROUTER_PORT
    prefix: str = DEFAULT_PREFIX
    services: tuple[str, ...] = SERVICES
    env: dict[str, str] = field(default_factory=dict)  # extra environment for the services
    # Instances of a service beyond one (service -> count); each is a process of its own.
    instances: dict[str, int] = field(default_factory=dict)
    processes: dict[str, StackProcess] = field(default_factory=dict)
    # Popen handles exist only in the process that started the children (they reap them).
    _popens: dict[str, subprocess.Popen[bytes]] = field(
        init=False, default_factory=dict, repr=False
    )

    def __post_init__(self) -> None:
        for service, count in self.instances.items():
            if service not in self.services:
                raise ValueError(
                    f"instances of {service!r}, which this stack does not run "
                    f"({', '.join(self.services)})"
                )
            instance_names(service, count)  # a count below one: ValueError

    def service_names(self) -> list[str]:
        """Every service process's name, in start order (a service's instances together)."""
        return [
            name
            for service in self.services
            for name in instance_names(service, self.instances.get(service, 1))
        ]

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def client_settings(self) -> RuntimeSettings:
        return RuntimeSettings(
            prefix=self.prefix, zenoh=ZenohSettings(connect=[self.endpoint], connect_timeout_s=10)
        )

    def connect(self) -> Client:
        return Client.connect(self.client_settings())

    def process_env(self) -> dict[str, str]:
        env = dict(os.environ)
        env.update(
            LENSDFF_ZENOH_MODE="client",
            LENSDFF_ZENOH_CONNECT=self.endpoint,
            LENSDFF_PREFIX=self.prefix,
            PYTHONUNBUFFERED="1",
        )
        env.update(self.env)
        return env

    # ---- start --------------------------------------------------------------------
    def up(self, timeout_s: float = 120.0) -> dict[str, Health]:
        """Start router and services (detached), wait until every service is healthy."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        running = [p.name for p in self.processes.values() if p.alive()]
        if running:
            raise RuntimeError(f"stack in {self.run_dir} already runs {', '.join(running)}")
        if port_in_use(self.port):
            # The services would join whatever listens there and mix with its services.
            raise UnavailableError(
                f"port {self.port} is already in use (another stack's router? "
                "`lensdff stack status`, or choose another with --port)"
            )
        self.start(ROUTER)
        self._wait_port(timeout_s=15.0)
        for name in self.service_names():
            self.start(name)
        return self.wait_healthy(timeout_s)

    def start(self, name: str) -> StackProcess:
        """Start (or restart) one process of the stack."""
        log_path = self.run_dir / f"{name}.log"
        with open(log_path, "ab") as log_file:
            popen = subprocess.Popen(
                _command(name, self.endpoint),
                env=self.process_env(),
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # outlives `stack up`; Ctrl-C in a shell spares it
            )
        self._popens[name] = popen  # first: down() stops it even if recording is cut
        process = StackProcess(
            name, popen.pid, psutil.Process(popen.pid).create_time(), str(log_path)
        )
        self.processes[name] = process
        self.save()
        return process

    def _wait_port(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._check_exited([ROUTER])
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)
        raise UnavailableError(f"router did not listen on port {self.port} within {timeout_s} s")

    def _check_exited(self, names: Iterable[str]) -> None:
        for name in names:
            process = self.processes.get(name)
            if process is not None and not process.alive():
                raise UnavailableError(
                    f"{name} exited during start-up; last lines of {process.log_path}:\n"
                    + tail(process.log_path)
                )

    def wait_healthy(
        self, timeout_s: float = 120.0, services: Iterable[str] | None = None
    ) -> dict[str, Health]:
        """Wait until each process of `services` answers health (a service's name: every
        instance of it; a process name such as "evaluator-2": that one); their replies by
        process name. Every instance is asked at once (`Client.health_all`) and known by
        its pid, so each must answer itself, not another instance of its service."""
        wanted = self._processes_of(services)
        healthy: dict[str, Health] = {}
        deadline = time.monotonic() + timeout_s
        with self.connect() as client:
            while len(healthy) < len(wanted):
                self._check_exited(name for name in wanted if name not in healthy)
                waiting = [name for name in wanted if name not in healthy]
                for service in dict.fromkeys(service_of(name) for name in waiting):
                    try:
                        replies = client.health_all(service, timeout_s=2.0)
                    except LensdffError:
                        continue
                    by_pid = {reply.pid: reply for reply, _rtt_s in replies}
                    for name in waiting:
                        process = self.processes.get(name)
                        reply = by_pid.get(process.pid) if process is not None else None
                        if service_of(name) == service and reply is not None:
                            healthy[name] = reply
                if len(healthy) < len(wanted):
                    if time.monotonic() > deadline:
                        missing = [name for name in wanted if name not in healthy]
                        raise UnavailableError(
                            f"not healthy within {timeout_s:g} s: {', '.join(missing)}"
                        )
                    time.sleep(0.1)
        return healthy

    def _processes_of(self, services: Iterable[str] | None) -> list[str]:
        """Process names of `services` (a service's name: each instance of it)."""
        if services is None:
            return self.service_names()
        names: list[str] = []
        for item in services:
            instances = [name for name in self.service_names() if service_of(name) == item]
            names.extend(instances if item in SERVICES and instances else [item])
        return list(dict.fromkeys(names))

    # ---- stop ---------------------------------------------------------------------
    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        process = self.processes[name]
        if process.alive():
            os.kill(process.pid, sig)
        self._reap(name, timeout_s=10.0)

    def down(self, timeout_s: float = 15.0) -> list[str]:
        """SIGTERM the services, then the router; SIGKILL what outlives `timeout_s`."""
        services = [name for name in self.processes if name != ROUTER]
        routers = [ROUTER] if ROUTER in self.processes else []
        stopped = []
        for name, popen in self._popens.items():  # started here but cut off before recorded
            recorded = self.processes.get(name)
            if (recorded is None or recorded.pid != popen.pid) and popen.poll() is None:
                popen.kill()
                popen.wait()
        for group in (services, routers):  # services leave while the router is still up
            for name in group:
                if self.processes[name].alive():
                    os.kill(self.processes[name].pid, signal.SIGTERM)
                    stopped.append(name)
            deadline = time.monotonic() + timeout_s
            for name in group:
                if not self._reap(name, timeout_s=max(0.1, deadline - time.monotonic())):
                    log.warning("%s did not stop on SIGTERM; killing it", name)
                    os.kill(self.processes[name].pid, signal.SIGKILL)
                    self._reap(name, timeout_s=5.0)
        self.processes.clear()
        self.save()
        return stopped

    def _reap(self, name: str, timeout_s: float) -> bool:
        popen = self._popens.get(name)
        if popen is not None:
            try:
                popen.wait(timeout=timeout_s)
                return True
            except subprocess.TimeoutExpired:
                return False
        deadline = time.monotonic() + timeout_s
        while self.processes[name].alive():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)
        return True

    # ---- state file ---------------------------------------------------------------
    def save(self) -> None:
        state = {
            "port": self.port,
            "prefix": self.prefix,
            "services": list(self.services),
            "instances": self.instances,
            "env": self.env,
            "processes": {name: asdict(p) for name, p in self.processes.items()},
        }
        path = self.run_dir / STATE_FILE
        temporary = path.with_suffix(".tmp")
        temporary.write_text(json.dumps(state, indent=2))
        temporary.replace(path)

    @classmethod
    def load(cls, run_dir: Path) -> LocalStack | None:
        path = run_dir / STATE_FILE
        if not path.exists():
            return None
        state = json.loads(path.read_text())
        return cls(
            run_dir=run_dir,
            port=state["port"],
            prefix=state["prefix"],
            services=tuple(state["services"]),
            env=state.get("env", {}),
            instances=state.get("instances", {}),
            processes={name: StackProcess(**fields) for name, fields in state["processes"].items()},
        )


def tail(path: str | Path, lines: int = 20) -> str:
    try:
        text = Path(path).read_text(errors="replace")
    except OSError:
        return "(no log)"
    return "\n".join(text.splitlines()[-lines:])


def stack_env(stack: LocalStack) -> Mapping[str, str]:
    """The environment a shell needs to talk to this stack (printed by `stack up`)."""
    return {"LENSDFF_ZENOH_CONNECT": stack.endpoint, "LENSDFF_PREFIX": stack.prefix}
