"""Fuzz the live stack: thousands of hostile requests across every verb of every service.

The cases are those of the live fuzz test (`tests/integration/test_fuzz_live.py`, whose
generators this imports: generated and near-valid requests, then damaged: truncated,
bytes flipped, wrong type tags, adversarial header leaves, NaN/inf/huge/wrong-typed
scalars, broken array tables, NaN/inf array data, oversize payloads, random bytes),
--cases in all, split evenly over the verbs, drawn from --seed (random unless given;
printed first and last, so a run can be replayed with `--seed`).

Stack: a local stack already up (`lensdff stack up`, found by its state file in the
default run folder) is used as it is; otherwise one is started (LocalStack on a free
port, its own run folder, prefix and demo store, two demos recorded into the store from
perceived views, as the fuzz test's fixture does) and stopped at the end.

Checked, and counted on the last line:

* crashes: a service whose process (the pid it had at the start) is gone, or that does
  not answer `health` with status ok at the end; also checked after each verb.
* hangs: a request not answered, with a reply or a typed error, within its timeout
  (--timeout-s): the client's `timeout` error, or an answer later than that.
* errors: an answer other than ok, `bad_request` or `not_found` (e.g. `internal`).
* unrefused: a payload that can only be refused (NaN/inf or a huge number in a float
  field, over the size limit) answered otherwise.
* store_changed: the demo store's content (every table of its SQLite file, and the tau
  file beside it), the `demos/list` reply and the tau of the live backend differ after
  the run from before it. No valid write is ever sent: a `demos/add`, a `tau` that sets
  a value, a `demos/delete` or `demos/validation` of a stored demo that the codec here
  decodes as a valid request is withheld (counted `withheld`, not in `cases`).

The last line is machine-readable:
`cases=... crashes=0 hangs=0 seed=... errors=... unrefused=... store_changed=... ...`;
the exit status is 1 when any of crashes, hangs, errors, unrefused, store_changed is
not 0.

    .venv/bin/python benchmarks/fuzz.py                     # 2,001 cases, random seed
    .venv/bin/python benchmarks/fuzz.py --cases 230 --seed 7
"""

from __future__ import annotations

import argparse
import hashlib
import math
import random
import shutil
import sqlite3
import sys
import tempfile
import time
import uuid
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
# The generators live with the live fuzz test (and its helpers: conftest, grasps, strategies).
sys.path[:0] = [str(REPO / "tests"), str(REPO / "tests" / "integration")]

import test_fuzz_live as fuzzing  # noqa: E402
from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import seed as hypothesis_seed  # noqa: E402
from lensdff.app.stack import LocalStack, default_run_dir, free_port  # noqa: E402
from lensdff.shared import codec  # noqa: E402
from lensdff.shared import messages as m  # noqa: E402
from lensdff.shared.client import Client  # noqa: E402
from lensdff.shared.errors import LensdffError  # noqa: E402
from lensdff.shared.verbs import VerbContract  # noqa: E402

ACCEPTED = ("ok", "bad_request", "not_found")
WRITE_VERBS = ("demos/add", "demos/delete", "demos/validation", "tau")
DEMO_STORE = "demos.sqlite3"
TAU_FILE = "tau.json"  # beside the store (services/distill/store.py TAU_FILE)


def running_stack() -> LocalStack | None:
    """The stack `lensdff stack up` left running in the default run folder, if all of it runs."""
    stack = LocalStack.load(default_run_dir())
    if stack is None or not stack.processes:
        return None
    return stack if all(p.alive() for p in stack.processes.values()) else None


def store_digest(store: Path) -> str:
    """SHA-256 of the store's content: every row of every table of its SQLite file (read
    only, so nothing is written), and the tau file beside it."""
    digest = hashlib.sha256()
    if store.exists():
        with sqlite3.connect(f"file:{store}?mode=ro", uri=True) as db:
            tables = [
                row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type='table'")
            ]
            for table in sorted(tables):
                rows = sorted(
                    hashlib.sha256(repr(row).encode()).hexdigest()
                    for row in db.execute(f'SELECT * FROM "{table}"')
                )
                digest.update(f"{table}:{len(rows)}:{''.join(rows)}".encode())
        db.close()
    tau = store.parent / TAU_FILE
    digest.update(tau.read_bytes() if tau.exists() else b"(no tau file)")
    return digest.hexdigest()


def visible_state(client: Client, backend: str) -> str:
    """What a client sees of the store: the demo listing and the backend's tau."""
    listed = client.request("distill", "demos/list", timeout_s=30)
    tau = client.request("distill", "tau", m.TauRequest(backend=backend), timeout_s=30)
    return listed.model_dump_json() + tau.model_dump_json()


def is_valid_write(verb: VerbContract, payload: bytes, stored_ids: set[str]) -> bool:
    """Whether `payload` would change the store if the service accepted it."""
    if verb.name not in WRITE_VERBS:
        return False
    try:
        request = codec.decode(payload, verb.request)
    except LensdffError:
        return False  # the service decodes it the same way: refused, nothing written
    if isinstance(request, m.TauRequest):
        return request.tau is not None
    if isinstance(request, (m.DemoDeleteRequest, m.DemoValidationRequest)):
        return request.demo_id in stored_ids
    return True


class Tally:
    def __init__(self) -> None:
        self.outcomes: Counter[str] = Counter()
        self.mutations: Counter[str] = Counter()
        # scalar_leaf and float_field cases: mutation (leaf type, value kind) -> outcome
        self.scalars: Counter[str] = Counter()
        self.problems: Counter[str] = Counter()  # hangs, errors, unrefused
        self.examples: list[str] = []
        self.withheld = 0
        self.slowest_s = 0.0

    @property
    def cases(self) -> int:
        return sum(self.outcomes.values())

    def note(self, kind: str, text: str) -> None:
        self.problems[kind] += 1
        if len(self.examples) < 20:
            self.examples.append(f"{kind}: {text}"[:300])


def fuzz_verb(
    client: Client,
    service: str,
    verb: VerbContract,
    near: Any,
    quota: int,
    seed: int,
    timeout_s: float,
    stored_ids: set[str],
    tally: Tally,
) -> int:
    """Send `quota` cases of `service/verb`; returns how many were sent."""
    sent = 0
    name = f"{service}/{verb.name}"

    @settings(
        max_examples=quota,
        deadline=None,
        database=None,
        phases=[Phase.generate],  # nothing raises in here: no shrinking to do
        suppress_health_check=list(HealthCheck),
    )
    @given(case=fuzzing.payloads(service, verb, near))
    def one(case: tuple[str, bytes, m.Message]) -> None:
        nonlocal sent
        mutation, payload, _request = case
        if sent >= quota:
            return
        if is_valid_write(verb, payload, stored_ids):
            tally.withheld += 1
            return
        outcome, elapsed, detail = send(client, service, verb.name, payload, timeout_s)
        sent += 1
        tally.outcomes[outcome] += 1
        base = mutation.removeprefix("near:")
        tally.mutations[base.split(":")[0]] += 1
        if base.startswith(("scalar_leaf:", "float_field:")):
            tally.scalars[f"{base}->{outcome}"] += 1
        tally.slowest_s = max(tally.slowest_s, elapsed)
        where = f"{name} {mutation}: {outcome} in {elapsed:.1f} s {detail}"
        if outcome == "timeout" or elapsed >= timeout_s:
            tally.note("hang", where)
        elif outcome not in ACCEPTED:
            tally.note("error", where)
        elif fuzzing.must_refuse(mutation) and outcome != "bad_request":
            tally.note("unrefused", where)

    # Rounds with derived seeds until the quota is met: hypothesis stops early on verbs
    # whose requests have few distinct forms, and withheld writes are not cases.
    for round_index in range(50):
        if sent >= quota:
            break
        before = sent
        hypothesis_seed(seed * 1000 + round_index)(one)()
        if sent == before:
            break
    return sent


def send(
    client: Client, service: str, verb: str, payload: bytes, timeout_s: float
) -> tuple[str, float, str]:
    started = time.monotonic()
    try:
        client.request_bytes(service, verb, payload, timeout_s=timeout_s)
        return "ok", time.monotonic() - started, ""
    except LensdffError as error:
        return error.code, time.monotonic() - started, str(error)[:160]


def service_state(stack: LocalStack, client: Client, service: str, pid: int) -> str | None:
    """None if `service` still runs as `pid` and answers health ok, else what is wrong."""
    process = stack.processes[service]
    if not process.alive() or process.pid != pid:
        return f"{service}: process {pid} is gone"
    try:
        health = client.request(service, "health", timeout_s=10)
    except LensdffError as error:
        return f"{service}: health failed: {error}"
    if not isinstance(health, m.Health) or health.pid != pid or health.status != "ok":
        return f"{service}: health {health!r:.200}"
    return None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", type=int, default=2000, help="at least this many, in all")
    parser.add_argument("--seed", type=int, help="the run's seed (default: random)")
    parser.add_argument("--timeout-s", type=float, default=fuzzing.CONFIG.timeout_s)
    parser.add_argument("--new-stack", action="store_true", help="start a stack even if one is up")
    parser.add_argument("--keep", action="store_true", help="leave a started stack's folder")
    args = parser.parse_args(argv)
    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(2**32)
    print(f"seed={seed} (replay: --seed {seed})", flush=True)

    stack = None if args.new_stack else running_stack()
    started = stack is None
    if stack is None:
        run_dir = Path(tempfile.mkdtemp(prefix="lensdff-fuzz-"))
        # The fuzz test's configuration: one verb per service with a small payload limit,
        # so oversize payloads of those verbs are cheap to send.
        limits = ",".join(
            f"{verb}={fuzzing.CONFIG.small_limit_bytes}"
            for verb in fuzzing.SMALL_LIMIT_VERBS.values()
        )
        stack = LocalStack(
            run_dir=run_dir,
            port=free_port(),
            prefix=f"fuzz-{uuid.uuid4().hex[:8]}",
            env={"LENSDFF_DATA_DIR": str(run_dir / "data"), "LENSDFF_MAX_PAYLOAD": limits},
        )
        print(f"starting a stack in {run_dir}", flush=True)
        t0 = time.monotonic()
        stack.up(timeout_s=300)
        print(f"stack up in {time.monotonic() - t0:.1f} s", flush=True)
    else:
        # Its payload limits are its own: oversize cases are sized by the verbs' defaults.
        fuzzing.SMALL_LIMIT_VERBS.clear()
        print(f"using the running stack in {stack.run_dir} (prefix {stack.prefix})", flush=True)
    try:
        return run(stack, args, seed, started)
    finally:
        if started:
            stack.down()
            if not args.keep:
                shutil.rmtree(stack.run_dir, ignore_errors=True)


def run(stack: LocalStack, args: argparse.Namespace, seed: int, started: bool) -> int:
    t_start = time.monotonic()
    with stack.connect() as client:
        live = fuzzing.gather_live(client, add_demos=started)
        pids = {service: stack.processes[service].pid for service in stack.services}
        store = Path(client.request("distill", "health", timeout_s=30).backends["store"])
        stored_ids = {d.demo_id for d in client.request("distill", "demos/list").demos}
        digest_before = store_digest(store)
        visible_before = visible_state(client, live.backend)
        print(
            f"{len(stored_ids)} demos stored, store {store} digest {digest_before[:16]}",
            flush=True,
        )
        verbs = [(s, v) for s, v in fuzzing.VERBS if s in stack.services]
        quota = math.ceil(args.cases / len(verbs))
        tally = Tally()
        crashes: list[str] = []
        t_fuzz = time.monotonic()
        for index, (service, verb) in enumerate(verbs):
            name = f"{service}/{verb.name}"
            make_near: Callable[[Any], Any] | None = fuzzing.NEAR_VALID.get(name)
            if name == "distill/field" and not live.demos:
                make_near = None  # no stored demo to build field requests on
            near = make_near(live) if make_near is not None else None
            t0 = time.monotonic()
            sent = fuzz_verb(
                client,
                service,
                verb,
                near,
                quota,
                seed + index,
                args.timeout_s,
                stored_ids,
                tally,
            )
            wrong = service_state(stack, client, service, pids[service])
            if wrong is not None:
                crashes.append(wrong)
            print(
                f"{name:<24} {sent:4d} cases {time.monotonic() - t0:6.1f} s "
                f"{'CRASHED: ' + wrong if wrong else 'alive'}",
                flush=True,
            )
        fuzz_s = time.monotonic() - t_fuzz
        for service, pid in pids.items():  # every service, once more at the end
            wrong = service_state(stack, client, service, pid)
            if wrong is not None and not any(c.startswith(f"{service}:") for c in crashes):
                crashes.append(wrong)
        digest_after = store_digest(store)
        visible_after = visible_state(client, live.backend)
    store_changed = int(digest_after != digest_before) + int(visible_after != visible_before)
    for text in [*crashes, *tally.examples]:
        print(f"  {text}")
    print("outcomes: " + ", ".join(f"{k} {n}" for k, n in tally.outcomes.most_common()))
    print("mutations: " + ", ".join(f"{k} {n}" for k, n in tally.mutations.most_common()))
    print("scalars: " + ", ".join(f"{k} {n}" for k, n in sorted(tally.scalars.items())))
    print(f"store digest before {digest_before[:16]} after {digest_after[:16]}")
    figures = {
        "cases": tally.cases,
        "crashes": len(crashes),
        "hangs": tally.problems["hang"],
        "seed": seed,
        "errors": tally.problems["error"],
        "unrefused": tally.problems["unrefused"],
        "store_changed": store_changed,
        "withheld": tally.withheld,
        # NaN/inf or huge where a float goes (float_field, scalar_leaf:float): all refused
        "non_finite_or_huge_floats": sum(
            n for k, n in tally.scalars.items() if fuzzing.must_refuse(k.split("->")[0])
        ),
        "ok": tally.outcomes["ok"],
        "bad_request": tally.outcomes["bad_request"],
        "not_found": tally.outcomes["not_found"],
        "verbs": len(verbs),
        "slowest_s": f"{tally.slowest_s:.2f}",
        "fuzz_s": f"{fuzz_s:.0f}",
        "total_s": f"{time.monotonic() - t_start:.0f}",
    }
    print(" ".join(f"{k}={v}" for k, v in figures.items()), flush=True)
    bad = ("crashes", "hangs", "errors", "unrefused", "store_changed")
    return 1 if any(figures[k] for k in bad) else 0


if __name__ == "__main__":
    sys.exit(main())
