"""A worker on "another host": its own network namespace, whose 127.0.0.1 the API cannot reach.

`rolah serve --workers 0` (the API) here; `rolah worker --api-url ...` under `unshare --net`
(tests/helpers/netns.py), reaching the API only through a Unix-socket bridge to its port and
the SQLite queue through the shared data dir. The job's viser view listens on the worker's
loopback only; from the API's side that port is closed, yet the dashboard's
/jobs/ID/live/ page and its websocket answer through the API, with the token, over the
tunnel the worker opened. When the job ends (cancelled) the websocket closes and the tunnel with it.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets
from websockets.typing import Subprotocol

from server.db import Database
from server.models import Job
from tests.helpers.browser import CHROMIUM, launch
from tests.helpers.configs import TINY_TRAIN
from tests.helpers.netns import unshare_works
from tests.helpers.service import (
    Service,
    alive,
    get_job,
    start_service,
    stop_service,
    submit_train,
    wait_for,
)

pytestmark = [
    pytest.mark.sqlite_only,  # the namespace reaches the queue through the shared data dir
    pytest.mark.skipif(unshare_works() is not None, reason=f"{unshare_works()}"),
]
ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Remote:
    service: Service
    worker: subprocess.Popen[bytes]
    bridge: subprocess.Popen[bytes]
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")


def clean_env(data_dir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROLAH_")}
    return env | {"ROLAH_DATA_DIR": str(data_dir), "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def start_remote_worker(service: Service, base: Path) -> Remote:
    sock = base / "api.sock"
    env = clean_env(service.data_dir)
    outside = [sys.executable, "-m", "tests.helpers.netns", "outside", str(sock), str(service.port)]
    bridge = subprocess.Popen(outside, env=env, cwd=ROOT)
    wait_for(sock.exists, 10, "the bridge's socket")
    worker = [sys.executable, "-m", "worker.cli", "worker", "--api-url", service.base]
    worker += ["--poll-interval", "0.3", "--lease-seconds", "5", "--worker-cores", "1"]
    env |= {"ROLAH_LIVE_RENDER_EVERY": "1", "ROLAH_LIVE_STEPS": "30"}
    inside = [sys.executable, "-m", "tests.helpers.netns", "inside", str(sock), str(service.port)]
    log_path = base / "worker.log"
    with open(log_path, "ab") as log:
        proc = subprocess.Popen(
            ["unshare", "--net", *inside, "--", *worker],
            env=env,
            cwd=ROOT,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    return Remote(service, proc, bridge, log_path)


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture
def remote(tmp_path: Path) -> Iterator[Remote]:
    service = start_service(tmp_path / "data", tmp_path / "serve.log", workers=0)
    remote = start_remote_worker(service, tmp_path)
    try:
        yield remote
    finally:
        stop(remote.worker)
        stop(remote.bridge)
        for pid in service.seen_pids:  # the worker itself, in case its launcher left it
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
        stop_service(service)


def viser_protocol() -> Subprotocol:
    import viser

    return Subprotocol(f"viser-v{viser.__version__}")


def port_is_closed_here(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=3).close()
    except ConnectionRefusedError:
        return True
    return False


async def watch(service: Service, job_id: int, c: httpx.Client) -> tuple[int, int, int | None]:
    """The live view's websocket through the API, as the browser opens it: read until it has
    carried the scene, frames and panels, then cancel the job; (messages, bytes, the close
    code once the job ended)."""
    url = f"ws://127.0.0.1:{service.port}/jobs/{job_id}/live/"
    headers = {"Cookie": f"rolah_token={service.token}", "Origin": service.base}
    count = size = 0
    async with websockets.connect(
        url, additional_headers=headers, subprotocols=[viser_protocol()], max_size=2**26
    ) as ws:
        assert ws.subprotocol == viser_protocol()
        async with asyncio.timeout(60):
            while count < 20 or size < 200_000:
                first = await ws.recv(decode=False)
                count, size = count + 1, size + len(first)
        cancel = await asyncio.to_thread(c.post, f"/api/v1/jobs/{job_id}/cancel")
        assert cancel.status_code == 200, cancel.text
        try:
            async with asyncio.timeout(60):
                async for rest in ws:
                    count, size = count + 1, size + len(rest)
        except TimeoutError:
            raise AssertionError(f"the websocket outlived the job: {get_job(c, job_id)}") from None
        return count, size, ws.close_code


def herd_panel_in_chromium(service: Service, live: str, profile: Path) -> str:
    """The live view in headless Chromium through the API, its token in the cookie: the herd
    panel's title once viser's client has drawn it over the relayed websocket; or why not."""
    if not CHROMIUM.exists():
        return f"skipped: no {CHROMIUM}"
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return "skipped: no playwright"
    cookie: dict[str, Any] = {"name": "rolah_token", "value": service.token}
    cookie |= {"domain": "127.0.0.1", "path": "/jobs", "httpOnly": True, "sameSite": "Strict"}
    with sync_playwright() as p:
        context = launch(p, profile)
        try:
            context.add_cookies([cookie])
            page = context.new_page()
            page.goto(service.base + live)
            page.get_by_text("Herd ranking").wait_for(timeout=60_000)
            return "Herd ranking"
        finally:
            context.close()


def live_port(service: Service, job_id: int) -> int:
    """The port the worker stored on the job row: its viser's, on its own loopback."""
    db = Database(service.url)
    try:
        with db.read() as s:
            job = s.get(Job, job_id)
            assert job is not None and job.live_port is not None
            return int(job.live_port)
    finally:
        db.dispose()


@pytest.mark.slow  # about 30 s; CI runs it (-m "slow or not slow")
def test_a_worker_in_its_own_network_namespace_shows_its_live_view_through_the_api(
    remote: Remote, tmp_path: Path
) -> None:
    service = remote.service
    with service.client() as c:
        wait_for(lambda: service.workers(c), 60, "the remote worker to register")
        worker = service.workers(c)[0]
        here = os.readlink("/proc/self/ns/net")
        assert os.readlink(f"/proc/{worker['pid']}/ns/net") != here  # another network
        job = submit_train(c, {**TINY_TRAIN, "iterations": 500, "checkpoint_interval": 100})
        live = f"/jobs/{job['id']}/live/"
        wait_for(lambda: c.get(live).status_code == 200, 120, "the live view through the API")
        port = live_port(service, job["id"])
        assert port_is_closed_here(port), f"127.0.0.1:{port} answers on the API's side"
        r = c.get(live)
        assert "<title>Viser</title>" in r.text and service.token not in r.text
        assert httpx.get(service.base + live).status_code == 401  # no token: no page
        seen = herd_panel_in_chromium(service, live, tmp_path / "profile")
        assert seen in ("Herd ranking", f"skipped: no {CHROMIUM}", "skipped: no playwright")
        count, size, code = asyncio.run(watch(service, job["id"], c))
        assert count >= 20 and size >= 200_000, (count, size)  # the scene, frames, panels
        assert code in (1000, 1001), code
        wait_for(lambda: get_job(c, job["id"])["status"] != "running", 30, "the job to end")
        assert get_job(c, job["id"])["status"] == "cancelled"
        assert c.get(live).status_code == 404
    wait_for(lambda: "live view detached" in remote.log(), 10, "the worker to close the tunnel")
    assert service.token not in remote.log() and service.token not in service.log()
