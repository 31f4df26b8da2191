"""Outside policies end to end: an SB3 PPO trained here for a few thousand steps (seed 0),
its ONNX export and its TorchScript, evaluated by `rolah evaluate` (a subprocess) and by
evaluate jobs of a real `rolah serve`: the same seeds give the same results.json numbers.
The SB3 job also faces a ROLAH run's herd (cross_herd), trained by the same service."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.helpers.configs import TINY_TRAIN
from tests.helpers.outside import export_onnx, export_torchscript, sb3_actor_module, sb3_ppo
from tests.helpers.service import (
    Service,
    get_job,
    start_service,
    stop_service,
    submit_train,
    wait_for,
)

ROOT = Path(__file__).resolve().parents[2]
TESTS = {
    "episodes": 2,
    "grid": "mass=0.8:1.2:2,friction=0.9:1.1:2",
    "noise": 0.1,
    "worst_adversary_seeds": 1,
    "worst_adversary_iterations": 3,
    "worst_adversary_min_iterations": 1,
    "worst_adversary_batch_size": 300,
    "horizon": 200,
    "own_herd": False,
}
FLAGS = [
    "--episodes=2",
    "--grid=mass=0.8:1.2:2,friction=0.9:1.1:2",
    "--noise=0.1",
    "--worst-adversary-seeds=1",
    "--worst-adversary-iterations=3",
    "--worst-adversary-min-iterations=1",
    "--worst-adversary-batch-size=300",
    "--horizon=200",
    "--no-own-herd",
    "--num-procs=1",
]


@pytest.fixture(scope="module")
def one_core_service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Service]:
    """One worker on one core: its jobs run in one rollout process, as the CLI's here."""
    base = tmp_path_factory.mktemp("service")
    svc = start_service(
        base / "data", base / "serve.log", workers=1, extra_env={"ROLAH_WORKER_CORES": "1"}
    )
    try:
        yield svc
    finally:
        stop_service(svc)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """SB3 PPO, 2,048 steps, seed 0, saved; its actor as ONNX and as TorchScript."""
    out = tmp_path_factory.mktemp("policies")
    model = sb3_ppo(steps=2048, seed=0)
    model.save(out / "ppo.zip")
    actor = sb3_actor_module(model)
    return {
        "sb3": out / "ppo.zip",
        "onnx": export_onnx(actor, 11, out / "ppo.onnx"),
        "torchscript": export_torchscript(actor, out / "ppo.pt"),
    }


def cli(path: Path, fmt: str, out: Path, *extra: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "worker.cli", "evaluate", str(path), "--env", "Hopper-v5"]
    cmd += ["--policy-format", fmt, *FLAGS, *extra, "--out", str(out), "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # as tests/helpers/service.py runs the service
    subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True, timeout=300)
    results: dict[str, Any] = json.loads((out / "results.json").read_text())
    return results


def job(c: httpx.Client, path: Path, fmt: str, **fields: Any) -> dict[str, Any]:
    r = c.post(
        "/api/v1/policies", params={"format": fmt, "env_id": "Hopper-v5"}, content=path.read_bytes()
    )
    assert r.status_code == 201, r.text
    body = {"kind": "evaluate", "policy_id": r.json()["id"], "tests": TESTS, **fields}
    submitted = c.post("/api/v1/jobs", json=body)
    assert submitted.status_code == 201, submitted.text
    return finished(c, submitted.json()["id"])


def finished(c: httpx.Client, job_id: int) -> dict[str, Any]:
    def done() -> dict[str, Any] | None:
        j = get_job(c, job_id)
        assert j["status"] not in ("failed", "cancelled"), j
        return j if j["status"] == "succeeded" else None

    result: dict[str, Any] = wait_for(done, 240, f"job {job_id}")["result"]
    return result


def numbers(results: dict[str, Any]) -> dict[str, Any]:
    """What both must agree on: every test's numbers (a herd's source path aside)."""
    d = {k: dict(v) for k, v in results["disturbances"].items()}
    d.get("cross_herd", {}).pop("source", None)
    return {"disturbances": d, "grid": results["grid"], "herd_gap": results["herd_gap"]}


@pytest.mark.slow  # about a minute; CI runs it (-m "slow or not slow")
def test_sb3_through_the_cli_and_an_evaluate_job_gives_the_same_numbers(
    one_core_service: Service, files: dict[str, Path], tmp_path: Path
) -> None:
    with one_core_service.client() as c:
        train = finished(c, submit_train(c, TINY_TRAIN)["id"])
        assert train["iterations"] == TINY_TRAIN["iterations"]
        rows = c.get("/api/v1/jobs/1/checkpoints").json()
        herd = tmp_path / "herd.pt"
        herd.write_bytes(c.get(rows[-1]["download_url"]).content)
        by_job = job(c, files["sb3"], "sb3", cross_herd_checkpoint_id=rows[-1]["id"])
    by_cli = cli(files["sb3"], "sb3", tmp_path / "cli", f"--cross-herd={herd}")
    assert numbers(by_job) == numbers(by_cli)
    assert by_job["disturbances"]["cross_herd"]["herd_size"] == TINY_TRAIN["herd_size"]
    assert by_job["policy"]["sha256"] == by_cli["policy"]["sha256"]
    assert by_job["method"] == "sb3" and by_job["optimizer"] == "outside"


@pytest.mark.slow  # about 15 s; CI runs it (-m "slow or not slow")
def test_onnx_through_the_cli_and_an_evaluate_job_gives_the_same_numbers(
    one_core_service: Service, files: dict[str, Path], tmp_path: Path
) -> None:
    with one_core_service.client() as c:
        by_job = job(c, files["onnx"], "onnx")
    by_cli = cli(files["onnx"], "onnx", tmp_path / "cli")
    assert numbers(by_job) == numbers(by_cli)
    assert by_job["policy"]["format"] == "onnx"


@pytest.mark.slow  # about 10 s; CI runs it (-m "slow or not slow")
def test_torchscript_through_the_cli_gives_the_sb3_zips_numbers(
    files: dict[str, Path], tmp_path: Path
) -> None:
    """The same actor, scripted: the same torch ops, so the same returns as the zip's."""
    script = cli(files["torchscript"], "torchscript", tmp_path / "ts")
    zipped = cli(files["sb3"], "sb3", tmp_path / "zip")
    assert numbers(script) == numbers(zipped)
    assert script["policy"]["format"] == "torchscript"
