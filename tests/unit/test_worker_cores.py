"""How `rolah serve` divides the machine's cores among its workers."""

from __future__ import annotations

from server.serve import Supervisor, cores_per_worker
from server.settings import Settings
from worker.rl.cores import usable_cores


def test_each_worker_gets_its_share_of_the_cores(tmp_path) -> None:
    settings = Settings(data_dir=tmp_path)
    cores = usable_cores()
    assert cores_per_worker(settings, 1) == cores
    assert cores_per_worker(settings, 2) == max(1, cores // 2)
    assert cores_per_worker(settings, 10 * cores) == 1  # never none
    assert cores_per_worker(settings.model_copy(update={"worker_cores": 3}), 2) == 3


def test_the_workers_are_told_their_share(tmp_path) -> None:
    env = Supervisor(Settings(data_dir=tmp_path), 1, "INFO")._env()
    assert env["ROLAH_WORKER_CORES"] == str(usable_cores())
    env = Supervisor(Settings(data_dir=tmp_path, worker_cores=1), 4, "INFO")._env()
    assert env["ROLAH_WORKER_CORES"] == "1"
