"""What `rolah serve` prints when it starts: the URL, the token's file, the workers; no alembic."""

from __future__ import annotations

from pathlib import Path

from tests.helpers.service import start_service, stop_service, wait_for


def test_the_start_prints_what_a_user_needs_and_no_alembic_lines(tmp_path: Path) -> None:
    data = tmp_path / "data"
    service = start_service(data, tmp_path / "serve.log", workers=1, flags=["--grace", "5"])
    try:
        wait_for(lambda: "rolah serve is up" in service.log(), 10, "the start summary")
        text = service.log()
    finally:
        stop_service(service)
    lines = text.splitlines()
    assert f"rolah serve is up at http://127.0.0.1:{service.port}/" in text
    assert f"token      {data.resolve() / 'token'}" in text
    assert any(line.strip().startswith("workers    1 (pid ") for line in lines)
    assert not [line for line in lines if "alembic" in line.lower()], text
    assert not [line for line in lines if "Uvicorn running" in line or "startup" in line]
    assert service.token not in text  # its file is named, the token never printed
