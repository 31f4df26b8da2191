"""Schemathesis over the app's own OpenAPI schema, in process (docs/promises.md, promise 14).

For every operation in /openapi.json, generated requests (valid and invalid,
and undocumented methods) go through the whole ASGI stack, Host check included,
with the bearer token; CHECKS says what each response must satisfy. The database
holds a running job with a metric, two checkpoints, two artifacts (one the
replay's recording) and a worker, so small ids reach real rows and files.

Excluded: no operation of the schema. Not in it, so not fuzzed: the live view's
websocket relay (OpenAPI cannot describe websockets; tests/integration/test_live_proxy.py
covers it) and two `include_in_schema=False` routes (/jobs/ID/live redirect,
/jobs/ID/replay/rollout.viser). Hypothesis runs derandomized with a fixed
example budget, so CI sees the same requests every run (~1,600 in 30-45 s).
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    allow_header_conformance,
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
    unsupported_method,
)

from server import jobqueue
from server.app import create_app
from server.db import Database
from server.files import sha256_file
from server.live_proxy import RECORDING
from server.settings import Settings
from tests.helpers.api import TEST_HOSTS, TINY_TRAIN, TOKEN, fake_checkpoint

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    response_headers_conformance,
    negative_data_rejection,
    unsupported_method,
    allow_header_conformance,
]
"""No 5xx; status, content type, body and headers as documented; invalid input is a 4xx;
an undocumented method is a 405 whose `Allow` lists exactly the documented ones."""
AUTH = {"Authorization": f"Bearer {TOKEN}"}
EXAMPLES = 50
"""Hypothesis examples per operation (16), on top of schemathesis's boundary-value cases."""


def seed(db: Database, settings: Settings) -> None:
    """Job 1 running with checkpoints 1 and 2, a metric, two artifacts (one the replay's
    recording); job 2 queued; a worker."""
    jobqueue.enqueue(db, "train", TINY_TRAIN, total_iterations=4)
    lease, _ = fake_checkpoint(db, settings, 1, 1)
    root = settings.ensure_data_dir()
    path = root / "jobs" / "1" / "checkpoints" / "iter-0002.pt"
    path.write_bytes(b"ckpt-2")
    jobqueue.record_checkpoint(db, lease, 2, str(path.relative_to(root)), 6, sha256_file(path))
    jobqueue.record_metric(db, lease, 1, {"reward": 1.5})
    for name, content in [("results.json", b'{"ok": true}'), (RECORDING, b"viser")]:
        art = root / "jobs" / "1" / "artifacts" / name
        art.parent.mkdir(parents=True, exist_ok=True)
        art.write_bytes(content)
        jobqueue.record_artifact(
            db,
            lease,
            name,
            str(art.relative_to(root)),
            len(content),
            sha256_file(art),
            "application/octet-stream",
        )
    jobqueue.worker_seen(db, "w-1", hostname="h", pid=1, state="busy", job_id=1)
    jobqueue.enqueue(db, "train", TINY_TRAIN, total_iterations=4)


DATA = tempfile.TemporaryDirectory(prefix="rolah-fuzz-")  # removed at exit


def build_app() -> Any:
    """The app under test, built at import: parametrize needs its schema at collection.

    (`schemathesis.pytest.from_fixture` would defer this, but 4.32 breaks on pytest 9:
    `'Function' object has no attribute '_nodeid'`.) Loading the schema starts the
    app's lifespan (the migrations); schemathesis ends it at exit.
    """
    s = Settings(
        data_dir=Path(DATA.name) / "data",
        token=TOKEN,
        allowed_hosts=TEST_HOSTS,
        max_queued_jobs=20,
        live_view=False,
    )
    return create_app(s, run_reaper=False)


APP = build_app()
schema = schemathesis.openapi.from_asgi("/openapi.json", APP)  # starts it: migrations


@pytest.fixture(scope="module", autouse=True)
def seeded() -> None:
    """Rows for the file and job routes, once, before the first operation runs."""
    seed(APP.state.db, APP.state.settings)


@pytest.mark.promise(14)
@schema.parametrize()
@settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@pytest.mark.slow  # about 5-10 s; CI runs it (-m "slow or not slow")
def test_every_operation_conforms_to_its_schema(case: Any) -> None:
    case.call_and_validate(headers=AUTH, checks=CHECKS)
