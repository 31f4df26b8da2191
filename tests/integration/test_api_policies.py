"""POST/GET /api/v1/policies and evaluate jobs naming policy_id, in process on a real SQLite:
a good file is stored once, content-addressed; a malformed, oversized or code-running one
is a 4xx naming the problem and stores nothing (no file, no row)."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from server.settings import Settings
from tests.helpers.outside import export_onnx, export_torchscript, malformed_sb3, sb3_ppo, small_mlp

URL = "/api/v1/policies"


@pytest.fixture(scope="module")
def sb3_zip(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    path = tmp_path_factory.mktemp("sb3") / "ppo.zip"
    sb3_ppo().save(path)
    return path.read_bytes()


def upload(client: TestClient, data: bytes, fmt: str = "sb3", env_id: str = "Hopper-v5"):
    return client.post(URL, params={"format": fmt, "env_id": env_id}, content=data)


def snapshot(settings: Settings) -> tuple[list[str], dict[str, int]]:
    """Every file under the data dir but the database's, and the row count of every table."""
    root = settings.data_dir
    files = sorted(
        str(p.relative_to(root)) for p in root.rglob("*") if p.is_file() and ".db" not in p.name
    )
    url = settings.resolved_database_url
    if not url.startswith("sqlite"):
        return files, {}
    con = sqlite3.connect(url.split("///", 1)[1])
    try:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        counts = {t: con.execute(f'SELECT COUNT(*) FROM "{t}"').fetchone()[0] for t in tables}
    finally:
        con.close()
    return files, counts


def test_an_sb3_zip_is_stored_once_and_read_back(client: TestClient, sb3_zip: bytes) -> None:
    r = upload(client, sb3_zip)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["format"] == "sb3" and body["env_id"] == "Hopper-v5"
    assert body["size"] == len(sb3_zip) and body["id"] == body["sha256"]
    assert body["info"]["net_arch"] == [16, 16] and body["info"]["activation_fn"] == "Tanh"
    again = upload(client, sb3_zip)
    assert again.status_code == 200 and again.json() == body
    assert client.get(f"{URL}/{body['id']}").json() == body
    assert [p["id"] for p in client.get(URL).json()["items"]] == [body["id"]]
    assert upload(client, sb3_zip, env_id="HalfCheetah-v5").status_code == 422  # 11 != 17 obs
    assert client.get(f"{URL}/{'0' * 64}").status_code == 404
    assert client.get(f"{URL}/..%2Fjobs").status_code in (404, 422)
    assert (
        client.post(
            URL,
            params={"format": "sb3", "env_id": "Hopper-v5"},
            content=sb3_zip,
            headers={"Authorization": "Bearer wrong"},
        ).status_code
        == 401
    )


def test_malformed_oversized_and_torchscript_files_are_4xx_and_store_nothing(
    client: TestClient, settings: Settings, sb3_zip: bytes, tmp_path: Path
) -> None:
    before = snapshot(settings)
    marker = tmp_path / "exploited"
    cases = {
        name: (data, "sb3", words) for name, (data, words) in malformed_sb3(sb3_zip, marker).items()
    }
    script = export_torchscript(small_mlp(), tmp_path / "p.pt").read_bytes()
    wide = export_onnx(small_mlp(11, 4), 11, tmp_path / "wide.onnx").read_bytes()
    cases |= {
        "garbage onnx": (b"\x08\x07garbage" * 30, "onnx", "not a valid ONNX model"),
        "onnx of 4 actions": (wide, "onnx", "expected (3, 3)"),
        "torchscript": (script, "torchscript", "runs code when loaded"),
        "unknown format": (sb3_zip, "pickle", "is not one of"),
        "empty": (b"", "onnx", "empty body"),
    }
    for name, (data, fmt, words) in cases.items():
        if len(data) > settings.max_body_bytes:
            continue  # the zip bomb's zip is small; anything larger is the oversized case's
        r = upload(client, data, fmt)
        assert r.status_code == 422, (name, r.status_code, r.text)
        assert words in r.text, (name, r.text)
    big = upload(client, b"PK" + b"\0" * (settings.max_body_bytes + 10))
    assert big.status_code == 413 and str(settings.max_body_bytes) in big.json()["detail"]
    bad_env = upload(client, sb3_zip, env_id="Ant-v5")
    assert bad_env.status_code == 422 and "env_id" in bad_env.text
    assert not marker.exists()
    assert snapshot(settings) == before
    assert not (settings.data_dir / "policies").exists()


def evaluate(client: TestClient, **fields: object):
    tests = {"grid": None, "own_herd": False, "episodes": 1}
    return client.post("/api/v1/jobs", json={"kind": "evaluate", "tests": tests, **fields})


def test_an_evaluate_job_names_exactly_one_agent(client: TestClient, sb3_zip: bytes) -> None:
    policy_id = upload(client, sb3_zip).json()["id"]
    neither = evaluate(client)
    assert neither.status_code == 422 and "exactly one" in neither.text
    both = evaluate(client, checkpoint_id=1, policy_id=policy_id)
    assert both.status_code == 422 and "checkpoint_id, policy_id" in both.text
    unknown = evaluate(client, policy_id="a" * 64)
    assert unknown.status_code == 422 and "no policy with id" in unknown.text
    assert unknown.json()["detail"][0]["loc"] == ["body", "policy_id"]
    herd = client.post(
        "/api/v1/jobs",
        json={"kind": "evaluate", "policy_id": policy_id, "tests": {"own_herd": True}},
    )
    assert herd.status_code == 422 and herd.json()["detail"][0]["loc"][-1] == "own_herd"
    assert client.get("/api/v1/jobs").json()["count"] == 0
    ok = evaluate(client, policy_id=policy_id)
    assert ok.status_code == 201, ok.text
    spec = ok.json()["spec"]
    assert spec["policy_id"] == policy_id and spec["env_id"] == "Hopper-v5"
    assert "checkpoint_id" not in spec
