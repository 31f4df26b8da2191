"""The stop grace a worker gets: its own setting, at most half of `rolah serve --grace`."""

from __future__ import annotations

from pathlib import Path

import pytest

from server.serve import Supervisor, worker_settings
from server.settings import Settings


@pytest.mark.parametrize(("own", "grace", "workers_get"), [(5.0, 10.0, 5.0), (5.0, 4.0, 2.0)])
def test_serve_gives_its_workers_at_most_half_its_grace(
    tmp_path: Path, own: float, grace: float, workers_get: float
) -> None:
    settings = Settings(data_dir=tmp_path, stop_grace_s=own)
    env = Supervisor(worker_settings(settings, grace), 1, "INFO")._env()
    assert float(env["ROLAH_STOP_GRACE_S"]) == workers_get
    assert settings.stop_grace_s == own  # the API process's own settings are untouched


def test_a_negative_stop_grace_is_refused_naming_the_flag(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    from worker.runner import main

    assert main(["--stop-grace", "-1"]) == 2
    assert "--stop-grace" in capsys.readouterr().err
