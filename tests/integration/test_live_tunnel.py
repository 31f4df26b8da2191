"""The live-view tunnel of a worker on another host (server/live_tunnel.py, worker/live/tunnel.py).

A real uvicorn server of the app on a 127.0.0.1 port, a real viser server, a real
`LiveTunnel`. The job row's `live_port` names a port nothing listens on, so a page or a
websocket that answers came through the tunnel, never the API's direct loopback path
(tests/acceptance/test_remote_live_view.py runs the worker in its own network namespace).
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import msgspec
import numpy as np
import pytest
import uvicorn
import websockets
from websockets.typing import Subprotocol

from server import jobqueue
from server.app import create_app
from server.db import Database
from server.live_frames import PART
from server.live_tunnel import ATTEMPT_HEADER, LEASE_HEADER
from server.models import JobStatus
from server.settings import Settings
from tests.helpers.api import TOKEN
from tests.helpers.configs import TINY_TRAIN
from tests.helpers.service import free_port, wait_for
from worker.live.tunnel import LiveTunnel, tunnel_url


@dataclass
class Api:
    server: uvicorn.Server
    thread: threading.Thread
    port: int

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(15)


def start_api(settings: Settings, port: int) -> Api:
    app = create_app(settings, run_reaper=False)
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    wait_for(lambda: server.started, 15, "uvicorn to start")
    return Api(server, thread, port)


@pytest.fixture
def api(settings: Settings, db: Database) -> Iterator[Api]:
    server = start_api(settings, free_port())
    yield server
    server.stop()


@dataclass
class Viser:
    server: Any
    text: Any

    @property
    def port(self) -> int:
        return int(self.server.get_port())


@pytest.fixture(scope="module")
def viser_view() -> Iterator[Viser]:
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    text = server.gui.add_text("echo", "a")
    rng = np.random.default_rng(0)
    points = rng.random((400_000, 3), dtype=np.float32)  # 4.8 MB: a message of several parts
    server.scene.add_point_cloud("/big", points=points, colors=(255, 0, 0), point_size=0.01)
    yield Viser(server, text)
    server.stop()


@pytest.fixture
def lease(db: Database) -> jobqueue.Lease:
    """A running job whose row names a port with nothing behind it."""
    jobqueue.enqueue(db, "train", TINY_TRAIN)
    claimed = jobqueue.claim(db, "remote-worker", 60.0)
    assert claimed is not None
    jobqueue.set_live_port(db, claimed[0], free_port())
    return claimed[0]


@pytest.fixture
def tunnels() -> Iterator[Callable[..., LiveTunnel]]:
    started: list[LiveTunnel] = []

    def start(api: Api, lease: jobqueue.Lease, port: int, token: str = TOKEN) -> LiveTunnel:
        tunnel = LiveTunnel(api.url, token, lease, port).start()
        started.append(tunnel)
        return tunnel

    yield start
    for tunnel in started:
        tunnel.close()


def page(api: Api, job_id: int, **headers: str) -> httpx.Response:
    return httpx.get(f"{api.url}/jobs/{job_id}/live/", headers=headers, timeout=15)


BEARER = {"Authorization": f"Bearer {TOKEN}"}


def viser_protocol() -> Subprotocol:
    import viser

    return Subprotocol(f"viser-v{viser.__version__}")


async def browse(api: Api, job_id: int, until: Callable[[bytes], bool]) -> list[bytes]:
    """The live view's websocket as the browser opens it (the cookie, the page's Origin):
    its messages until `until` holds for one (30 s at most)."""
    url = f"ws://127.0.0.1:{api.port}/jobs/{job_id}/live/"
    headers = {"Cookie": f"rolah_token={TOKEN}", "Origin": api.url}
    got: list[bytes] = []
    async with websockets.connect(
        url, additional_headers=headers, subprotocols=[viser_protocol()], max_size=2**26
    ) as ws:
        assert ws.subprotocol == viser_protocol()
        async with asyncio.timeout(30):
            while not got or not until(got[-1]):
                got.append(await ws.recv(decode=False))
    return got


def test_the_page_and_the_websocket_go_through_the_tunnel_both_ways(
    api: Api, lease: jobqueue.Lease, viser_view: Viser, tunnels: Any
) -> None:
    assert page(api, lease.job_id, **BEARER).status_code == 502  # nothing at live_port
    tunnel = tunnels(api, lease, viser_view.port)
    assert tunnel.attached.wait(10)
    r = page(api, lease.job_id, **BEARER)
    assert r.status_code == 200 and "<title>Viser</title>" in r.text
    assert len(r.content) > 500_000  # the whole client bundle, in parts
    messages = asyncio.run(browse(api, lease.job_id, lambda m: len(m) > 2 * PART))
    assert len(messages[-1]) > 2 * PART  # the scene with the point cloud (zstd), reassembled

    async def type_in_the_box() -> None:
        url = f"ws://127.0.0.1:{api.port}/jobs/{lease.job_id}/live/"
        update = {"type": "GuiUpdateMessage", "uuid": viser_view.text._impl.uuid}
        async with websockets.connect(
            url, additional_headers=BEARER, subprotocols=[viser_protocol()], max_size=2**26
        ) as ws:
            await ws.send(msgspec.msgpack.encode({**update, "updates": {"value": "b"}}))
            await ws.recv()

    asyncio.run(type_in_the_box())
    wait_for(lambda: viser_view.text.value == "b", 10, "the browser's message to reach viser")


def refused(url: str, headers: dict[str, str]) -> int:
    async def attempt() -> int:
        try:
            async with websockets.connect(url, additional_headers=headers, open_timeout=10):
                return 101
        except websockets.InvalidStatus as e:
            return int(e.response.status_code)

    return asyncio.run(attempt())


@pytest.mark.promise(12)
def test_without_the_token_the_tunnel_and_the_relayed_page_refuse(
    api: Api, lease: jobqueue.Lease, viser_view: Viser, tunnels: Any
) -> None:
    url = tunnel_url(api.url, lease.job_id)
    fence = {ATTEMPT_HEADER: str(lease.attempt), LEASE_HEADER: lease.token}
    assert refused(url, fence) == 403  # no token
    assert refused(url, {**fence, "Authorization": "Bearer wrong"}) == 403
    assert refused(url, {**fence, "Cookie": f"rolah_token={TOKEN}"}) == 403  # bearer only
    assert refused(url, {**fence, **BEARER, "Origin": api.url}) == 403  # never a browser
    wrong = tunnels(api, lease, viser_view.port, token="wrong-token")
    assert tunnels(api, lease, viser_view.port).attached.wait(10)
    assert not wrong.attached.is_set() and wrong.attaches == 0
    assert page(api, lease.job_id).status_code == 401
    assert page(api, lease.job_id, Authorization="Bearer wrong").status_code == 401
    live = f"ws://127.0.0.1:{api.port}/jobs/{lease.job_id}/live/"
    assert refused(live, {}) == 403  # closed with 1008 before it opens
    assert refused(live, {"Cookie": "rolah_token=wrong"}) == 403


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_only_the_running_attempt_attaches_and_a_new_one_replaces_it(
    api: Api, db: Database, lease: jobqueue.Lease, viser_view: Viser, tunnels: Any
) -> None:
    url = tunnel_url(api.url, lease.job_id)
    stale = {**BEARER, ATTEMPT_HEADER: str(lease.attempt), LEASE_HEADER: "not-the-lease"}
    assert refused(url, stale) == 403
    assert refused(url, {**stale, LEASE_HEADER: lease.token, ATTEMPT_HEADER: "7"}) == 403
    first = tunnels(api, lease, viser_view.port)
    assert first.attached.wait(10)
    # the worker is lost: its lease expires, the job is re-queued and claimed again
    jobqueue.reap(db, now=time.time() + 3600)
    claimed = jobqueue.claim(db, "another-worker", 60.0)
    assert claimed is not None and claimed[0].attempt == lease.attempt + 1
    jobqueue.set_live_port(db, claimed[0], free_port())
    assert page(api, lease.job_id, **BEARER).status_code == 502  # the old tunnel serves no more
    wait_for(lambda: not first.attached.is_set(), 10, "the stale attempt's tunnel to close")
    second = tunnels(api, claimed[0], viser_view.port)
    assert second.attached.wait(10)
    assert page(api, lease.job_id, **BEARER).status_code == 200
    time.sleep(1.5)  # the stale worker keeps knocking (0.5 s, 1 s, ...) and is refused
    assert first.attaches == 1 and not first.attached.is_set()
    again = tunnels(api, claimed[0], viser_view.port)  # the same attempt, reconnecting
    assert again.attached.wait(10)
    wait_for(lambda: not second.attached.is_set(), 10, "the replaced tunnel to close")


def test_the_tunnel_closes_when_the_job_ends(
    api: Api, db: Database, lease: jobqueue.Lease, viser_view: Viser, tunnels: Any
) -> None:
    tunnel = tunnels(api, lease, viser_view.port)
    assert tunnel.attached.wait(10)

    async def watch_then_finish() -> tuple[float, int | None]:
        url = f"ws://127.0.0.1:{api.port}/jobs/{lease.job_id}/live/"
        protocols = [viser_protocol()]
        async with websockets.connect(
            url, additional_headers=BEARER, subprotocols=protocols, max_size=2**26
        ) as ws:
            await ws.recv()
            await asyncio.to_thread(jobqueue.finish, db, lease, JobStatus.succeeded)
            start = time.monotonic()
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    await asyncio.wait_for(ws.recv(), 15)
            return time.monotonic() - start, ws.close_code

    waited, code = asyncio.run(watch_then_finish())
    assert waited < 5 and code == 1001  # the API's check every 2 s ended the tunnel
    assert page(api, lease.job_id, **BEARER).status_code == 404
    time.sleep(1.0)
    assert not tunnel.attached.is_set()  # and the worker's reconnect is refused


def test_the_tunnel_comes_back_after_the_api_restarts(
    settings: Settings, api: Api, lease: jobqueue.Lease, viser_view: Viser, tunnels: Any
) -> None:
    tunnel = tunnels(api, lease, viser_view.port)
    assert tunnel.attached.wait(10)
    api.stop()
    wait_for(lambda: not tunnel.attached.is_set(), 10, "the tunnel to drop")
    restarted = start_api(settings, api.port)
    try:
        wait_for(lambda: tunnel.attaches == 2 and tunnel.attached.is_set(), 20, "a reconnect")
        assert page(restarted, lease.job_id, **BEARER).status_code == 200
    finally:
        restarted.stop()
