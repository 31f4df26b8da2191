"""The fault campaign: stops and kills of real workers at chosen moments of every kind of job.

    .venv/bin/python benchmarks/fault_campaign.py --trials 120 --backend both \\
        --json docs/promises/fault-campaign.json

A real `rolah serve --workers 0` (the API; SQLite, or a database on a throwaway PostgreSQL
server) takes a stream of jobs: tiny trains, evaluations with plots, crosses against
another run's herd, evaluations of an outside policy (ONNX), and studies
(studies/smoke.json: train, evaluate and cross steps, a report after each). The first half of
the trials sees standalone jobs, the second half studies. The campaign is the workers'
supervisor: one `rolah worker` process at a time, each started with a
moment to stop at, chosen at random among those its next job can reach (claim, start-up,
the import of torch or mujoco, collection, update, checkpoint write, the evaluator's
episodes, plot write, results write, report write, finish; or a random delay). The
worker pauses there (its test hook, worker/test_pause.py); the campaign sends it SIGTERM
or SIGKILL (on PostgreSQL some trials restart the server there first), lets it go on,
waits for it to exit and starts the next one, which takes the job back. A moment the job
never reaches is replaced by a stop at a random time.

At the end two workers without a hook drain the queue and bring every study's report up
to date (a stop between a step's finish and its report leaves it to them), and the
campaign counts: stops injected; jobs that ended failed (goal 0), lost (never final;
goal 0), run again after they succeeded or redone past a registered checkpoint (goal 0);
studies failed (goal 0);
crashes counted against a job for a SIGTERM (goal 0); stopped workers that did not exit
cleanly (exit code, "Fatal Python error"); and the time from each stop to the job running
again (its next attempt's start: the worker's exit, a new worker's start-up, for a SIGKILL
the lease's expiry). The promise table (scripts/promise_table.py) prints the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from server.db import Database  # noqa: E402
from server.models import Artifact, Checkpoint, Job, JobDependency, JobEvent, Metric, Study  # noqa: E402
from server.studies import stale_reports  # noqa: E402
from tests.helpers import postgres  # noqa: E402
from tests.helpers.configs import TINY_TRAIN  # noqa: E402
from tests.helpers.service import Service, start_service, stop_service, wait_for  # noqa: E402

LEASE_S, STOP_GRACE_S = 3.0, 5.0
SERVE_FLAGS = ["--lease-seconds", "3", "--reaper-interval", "1", "--max-retries", "100"]
WORKER_FLAGS = ["--lease-seconds", "3", "--poll-interval", "0.3", "--stop-grace", "5"]
WORKER_FLAGS += ["--worker-cores", "1", "--keep-checkpoints", "0", "--log-level", "INFO"]
TRAIN = {**TINY_TRAIN, "iterations": 6}
EVAL_TESTS = {
    "episodes": 1,
    "grid": "mass=0.5:1.5:2,friction=1:1:1",
    "noise": 0.1,
    "random_adversary": False,
    "horizon": 100,
}
SMOKE = ROOT / "studies" / "smoke.json"
TRAINING = ("train",)
EVALUATING = ("evaluate", "cross", "outside")
MOMENTS: dict[str, tuple[str | None, tuple[str, ...]]] = {
    "claim": ("server.jobqueue:claim", ()),
    "start-up": ("worker.runner:run_job", ()),
    "import torch": ("torch", ()),
    "import mujoco": ("mujoco", ()),
    "collection": ("worker.rl.trainer:HerdTrainer._collect", TRAINING),
    "update": ("worker.rl.trainer:HerdTrainer._update_agent", TRAINING),
    "checkpoint write": ("worker.rl.trainer:HerdTrainer.save_checkpoint", TRAINING),
    "episodes": ("worker.rl.evaluator:Evaluator.episodes", EVALUATING),
    "plot write": ("worker.rl.eval_plots:grid_heatmap", EVALUATING),
    "results write": ("worker.rl.evaluation:write_outputs", EVALUATING),
    "report write": ("worker.study_report:refresh_report", ("study",)),
    "finish": ("server.jobqueue:finish", ()),
    "random": (None, ()),
}
"""moment -> (the worker's ROLAH_TEST_PAUSE_AT, the job kinds that reach it; () all)."""
SUBMITTED = ("train", "evaluate", "cross", "outside")


@dataclass
class Trial:
    moment: str
    signal: str
    pg_restart: bool = False
    reached: bool = False
    job_id: int | None = None
    job_kind: str | None = None
    attempt: int | None = None
    at: float = 0.0
    exit_code: int | None = None
    exit_s: float | None = None
    fatal: bool = False
    requeue_s: float | None = None
    resume_s: float | None = None


@dataclass
class Campaign:
    backend: str
    service: Service
    db: Database
    base: Path
    rng: random.Random
    pg: postgres.PgServer | None = None
    trials: list[Trial] = field(default_factory=list)
    bases: list[int] = field(default_factory=list)
    """Checkpoint ids of the finished trains the evaluations use (agent, herd)."""
    policy_id: str = ""
    fed: int = 0
    moments: tuple[str, ...] = tuple(MOMENTS)
    signals: tuple[str, ...] = ("SIGTERM", "SIGKILL")

    def client(self) -> httpx.Client:
        return self.service.client()


# --- jobs ---------------------------------------------------------------------------------


def job_kind(job: Job) -> str:
    if job.study_id is not None:
        return "study"
    if job.kind == "train":
        return "train"
    spec = job.spec or {}
    if spec.get("policy_id"):
        return "outside"
    return "cross" if spec.get("cross_herd_checkpoint_id") else "evaluate"


def _submit(c: httpx.Client, body: dict[str, Any]) -> int:
    r = c.post("/api/v1/jobs", json=body)
    if r.status_code != 201:
        raise RuntimeError(f"submit {body}: {r.status_code} {r.text}")
    return int(r.json()["id"])


def feed(cp: Campaign, studies: bool) -> None:
    """Keep two standalone jobs waiting (kinds in turn), or in the studies half one study
    under way: the halves keep the queue's order (oldest first) what next_kind reads."""
    with cp.db.read() as s:
        jobs = s.query(Job).all()
        known = s.query(Study).all()
    with cp.client() as c:
        if studies:
            if not any(_study_open(cp, st.id, jobs) for st in known):
                r = c.post("/api/v1/studies", json=json.loads(SMOKE.read_text()))
                r.raise_for_status()
            return
        open_ = [j for j in jobs if j.study_id is None and j.status in ("queued", "running")]
        for _ in range(max(0, 2 - len(open_))):
            kind = SUBMITTED[cp.fed % len(SUBMITTED)]
            cp.fed += 1
            body: dict[str, Any] = {"kind": "evaluate", "tests": EVAL_TESTS}
            if kind == "train":
                body = {"kind": "train", "config": TRAIN}
            elif kind == "outside":  # an outside policy has no herd of its own
                body |= {"policy_id": cp.policy_id, "tests": {**EVAL_TESTS, "own_herd": False}}
            else:
                body["checkpoint_id"] = cp.bases[0]
            if kind == "cross":
                body["cross_herd_checkpoint_id"] = cp.bases[1]
            _submit(c, body)


def _study_open(cp: Campaign, study_id: int, jobs: list[Job]) -> bool:
    return any(j.study_id == study_id and j.status in ("queued", "running") for j in jobs)


def next_kind(cp: Campaign) -> str | None:
    """The kind of job a new worker claims first: the oldest queued one not waiting."""
    with cp.db.read() as s:
        queued = s.query(Job).filter(Job.status == "queued").order_by(Job.id).all()
        deps = s.query(JobDependency).all()
        done = {j.id for j in s.query(Job).filter(Job.status == "succeeded")}
    waiting = {d.job_id for d in deps if d.needs_job_id not in done}
    ready = [j for j in queued if j.id not in waiting]
    return job_kind(ready[0]) if ready else None


def choose_moment(cp: Campaign, kind: str | None) -> str:
    study_like = ("study", *TRAINING, *EVALUATING) if kind == "study" else (kind,)
    fits = [m for m, (_, kinds) in MOMENTS.items() if not kinds or set(kinds) & set(study_like)]
    return cp.rng.choice([m for m in fits if m in cp.moments] or ["random"])


# --- workers ------------------------------------------------------------------------------


def start_worker(cp: Campaign, pause_at: str | None, marker: Path, log: Path) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ROLAH_")}
    env |= {"ROLAH_DATA_DIR": str(cp.service.data_dir), "ROLAH_DATABASE_URL": cp.service.url}
    env |= {"OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", "ROLAH_LIVE_VIEW": "false"}
    if pause_at:
        env |= {"ROLAH_TEST_PAUSE_AT": pause_at, "ROLAH_TEST_PAUSE_FILE": str(marker)}
    cmd = [sys.executable, "-m", "worker.cli", "worker", *WORKER_FLAGS]
    with open(log, "ab") as out:
        return subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)


def held_job(cp: Campaign, pid: int) -> Job | None:
    with cp.db.read() as s:
        return (
            s.query(Job)
            .filter(Job.status == "running", Job.worker_id.like(f"%-{pid}"))
            .one_or_none()
        )


def run_trial(cp: Campaign, n: int, studies: bool) -> Trial:
    feed(cp, studies)
    kind = next_kind(cp)
    trial = Trial(
        moment=choose_moment(cp, kind),
        signal=cp.rng.choice(cp.signals),
        pg_restart=cp.pg is not None and cp.rng.random() < 0.15,
    )
    marker, log = cp.base / f"pause-{n}", cp.base / f"worker-{n}.log"
    pause_at = MOMENTS[trial.moment][0]
    proc = start_worker(cp, pause_at, marker, log)
    deadline = time.monotonic() + (cp.rng.uniform(2, 10) if pause_at is None else 40)
    while time.monotonic() < deadline and not marker.exists() and proc.poll() is None:
        time.sleep(0.05)
    trial.reached = pause_at is not None and marker.exists()
    if pause_at is not None and not trial.reached:
        trial.moment = "random"  # the job never got there: the stop lands at a random time
    job = held_job(cp, proc.pid)
    if job is not None:
        trial.job_id, trial.job_kind, trial.attempt = job.id, job_kind(job), job.attempt
    if trial.pg_restart and cp.pg is not None:
        cp.pg.restart()
    trial.at = time.time()
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM if trial.signal == "SIGTERM" else signal.SIGKILL)
    marker.unlink(missing_ok=True)
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:  # hung: a failure of the stop; end it
        proc.kill()
        proc.wait()
    trial.exit_code, trial.exit_s = proc.returncode, time.time() - trial.at
    trial.fatal = "Fatal Python error" in log.read_text(errors="replace")
    return trial


def drain(cp: Campaign, timeout: float) -> None:
    """Two workers without a hook run what is left, then stop."""
    procs = [start_worker(cp, None, cp.base / "none", cp.base / f"drain-{i}.log") for i in (0, 1)]
    try:
        wait_for(lambda: not _open_jobs(cp), timeout, "every job to end", every=1.0)
        # a stop between a study job's finish and its report: idle workers repair it
        wait_for(lambda: not stale_reports(cp.db), 120, "every study report", every=1.0)
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=60)


def _open_jobs(cp: Campaign) -> list[int]:
    with cp.db.read() as s:
        return [j.id for j in s.query(Job).filter(Job.status.in_(["queued", "running"]))]


# --- setup --------------------------------------------------------------------------------


def prepare(cp: Campaign) -> None:
    """Two finished trains (their final checkpoints: the evaluations' agent and herd) and an
    outside policy, made by a worker without a hook."""
    from tests.helpers.outside import HOPPER_OBS, export_onnx, small_mlp

    with cp.client() as c:
        ids = [_submit(c, {"kind": "train", "config": {**TRAIN, "seed": s}}) for s in (0, 1)]
        proc = start_worker(cp, None, cp.base / "none", cp.base / "prepare.log")
        try:
            for job_id in ids:
                wait_for(_succeeded(cp, job_id), 300, f"train {job_id}")
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
        for job_id in ids:
            rows = c.get(f"/api/v1/jobs/{job_id}/checkpoints").json()
            cp.bases.append(max(rows, key=lambda r: r["iteration"])["id"])
        path = export_onnx(small_mlp(), HOPPER_OBS, cp.base / "policy.onnx")
        r = c.post(
            "/api/v1/policies",
            params={"format": "onnx", "env_id": "Hopper-v5"},
            content=path.read_bytes(),
        )
        r.raise_for_status()
        cp.policy_id = r.json()["id"]


def _succeeded(cp: Campaign, job_id: int) -> Callable[[], bool]:
    return lambda: _status(cp, job_id) == "succeeded"


def _status(cp: Campaign, job_id: int) -> str:
    with cp.db.read() as s:
        job = s.get(Job, job_id)
        assert job is not None
        assert job.status not in ("failed", "cancelled"), (job.status, job.error)
        return job.status


# --- the figures --------------------------------------------------------------------------


def attempt_ends(events: list[JobEvent]) -> dict[tuple[int, int], JobEvent]:
    """(job, attempt) -> the event that ended the attempt (from running)."""
    return {(e.job_id, e.attempt): e for e in events if e.from_status == "running"}


def attempt_starts(events: list[JobEvent]) -> dict[tuple[int, int], float]:
    return {(e.job_id, e.attempt): e.at for e in events if e.to_status == "running"}


def outcome(end: JobEvent | None) -> str:
    if end is None:
        return "none"
    if end.to_status == "queued":
        return "lease expired" if (end.message or "").startswith("lease expired") else "given back"
    return str(end.to_status)


def redone_past_checkpoint(s: Any, starts: dict[tuple[int, int], float]) -> list[dict[str, int]]:
    """Metric rows an attempt wrote for an iteration a checkpoint registered before that
    attempt began already held: work done twice past a checkpoint."""
    ckpts: dict[int, list[tuple[float, int]]] = {}
    for c in s.query(Checkpoint):
        ckpts.setdefault(c.job_id, []).append((c.created_at, c.iteration))
    out = []
    for m in s.query(Metric):
        began = starts.get((m.job_id, m.attempt))
        held = [it for at, it in ckpts.get(m.job_id, []) if began is not None and at < began]
        if held and m.iteration <= max(held):
            out.append({"job": m.job_id, "iteration": m.iteration, "attempt": m.attempt})
    return out


def figures(cp: Campaign) -> dict[str, Any]:
    with cp.db.read() as s:
        jobs = s.query(Job).all()
        events = s.query(JobEvent).order_by(JobEvent.at, JobEvent.id).all()
        starts, ends = attempt_starts(events), attempt_ends(events)
        redone = redone_past_checkpoint(s, starts)
        studies = [(st.id, _study_status(jobs, st.id)) for st in s.query(Study)]
        results = Counter(a.job_id for a in s.query(Artifact) if a.name == "results.json")
    succeeded_at = {e.job_id: e.at for e in reversed(events) if e.to_status == "succeeded"}
    ran_after_success = sorted(
        {
            e.job_id
            for e in events
            if e.to_status == "running" and e.at > succeeded_at.get(e.job_id, e.at)
        }
    )
    for t in cp.trials:
        if t.job_id is not None and t.attempt is not None:
            end, nxt = ends.get((t.job_id, t.attempt)), starts.get((t.job_id, t.attempt + 1))
            if end is not None and end.to_status == "queued":
                t.requeue_s = max(0.0, end.at - t.at)
            t.resume_s = None if nxt is None else max(0.0, nxt - t.at)
    return _summary(cp, jobs, ends, redone, studies, results, ran_after_success)


def _spread(v: list[float]) -> dict[str, float | int | None]:
    return {
        "n": len(v),
        "median": statistics.median(v) if v else None,
        "max": max(v) if v else None,
    }


def _study_status(jobs: list[Job], study_id: int) -> str:
    states = {j.status for j in jobs if j.study_id == study_id}
    for s in ("failed", "cancelled", "running", "queued"):
        if s in states:
            return s
    return "succeeded"


def _summary(
    cp: Campaign,
    jobs: list[Job],
    ends: dict[tuple[int, int], JobEvent],
    redone: list[dict[str, int]],
    studies: list[tuple[int, str]],
    results: Counter[int],
    ran_after_success: list[int],
) -> dict[str, Any]:
    trials = cp.trials
    by_outcome = Counter(
        (t.signal, outcome(ends.get((t.job_id, t.attempt))))
        for t in trials
        if t.job_id is not None and t.attempt is not None
    )
    sigterm_crashes = [
        t.job_id
        for t in trials
        if t.signal == "SIGTERM"
        and not t.pg_restart
        and outcome(ends.get((t.job_id or 0, t.attempt or 0))) == "lease expired"
    ]
    requeues = {
        sig: [t.requeue_s for t in trials if t.signal == sig and t.requeue_s is not None]
        for sig in ("SIGTERM", "SIGKILL")
    }
    resumes = {
        sig: [t.resume_s for t in trials if t.signal == sig and t.resume_s is not None]
        for sig in ("SIGTERM", "SIGKILL")
    }
    evaluations = [j for j in jobs if j.kind == "evaluate" and j.status == "succeeded"]
    return {
        "backend": cp.backend,
        "trials": len(trials),
        "stops": dict(Counter(t.signal for t in trials)),
        "postgresql_restarts": sum(t.pg_restart for t in trials),
        "moments": dict(Counter(t.moment for t in trials)),
        "moments_reached": sum(t.reached for t in trials),
        "job_kinds_hit": dict(Counter(t.job_kind or "none (idle)" for t in trials)),
        "attempt_outcomes": {f"{s}: {o}": n for (s, o), n in sorted(by_outcome.items())},
        "jobs": len(jobs),
        "jobs_succeeded": sum(j.status == "succeeded" for j in jobs),
        "jobs_failed": {j.id: j.error for j in jobs if j.status == "failed"},
        "jobs_cancelled": sum(j.status == "cancelled" for j in jobs),
        "jobs_lost": [j.id for j in jobs if j.status in ("queued", "running")],
        "jobs_run_after_success": ran_after_success,
        "iterations_redone_past_a_checkpoint": redone,
        "evaluations_with_results_twice": [j.id for j in evaluations if results[j.id] > 1],
        "studies": len(studies),
        "studies_failed": [i for i, st in studies if st != "succeeded"],
        "crashes_counted_for_a_sigterm": sigterm_crashes,
        "sigterm_exit_codes": dict(
            Counter(str(t.exit_code) for t in trials if t.signal == "SIGTERM")
        ),
        "sigterm_exit_s_max": max(
            (t.exit_s or 0.0 for t in trials if t.signal == "SIGTERM"), default=0.0
        ),
        "fatal_errors": sum(t.fatal for t in trials),
        "requeue_s": {sig: _spread(v) for sig, v in requeues.items()},
        "resume_s": {sig: _spread(v) for sig, v in resumes.items()},
        "trial_log": [asdict(t) for t in trials],
    }


# --- the campaign -------------------------------------------------------------------------


def run_backend(
    backend: str,
    trials: int,
    seed: int = 0,
    keep: bool = False,
    only: dict[str, Any] | None = None,
    database_url: str | None = None,
) -> dict[str, Any]:
    """`trials` stops on `backend`: on a throwaway PostgreSQL server of its own (restarted in
    some trials), or on `database_url` when given (no restarts: a test's database)."""
    base = Path(tempfile.mkdtemp(prefix=f"rolah-faults-{backend}-"))
    own = backend == "postgresql" and database_url is None
    pg = postgres.start_server() if own else None
    url = postgres.create_database(pg.admin_url, "faults") if pg else database_url
    service = start_service(
        base / "data", base / "serve.log", workers=0, flags=SERVE_FLAGS, database_url=url
    )
    cp = Campaign(
        backend, service, Database(service.url), base, random.Random(seed), pg, **(only or {})
    )
    started = time.time()
    try:
        prepare(cp)
        for n in range(trials):
            trial = run_trial(cp, n, studies=n >= trials // 2)
            cp.trials.append(trial)
            print(
                f"{backend} trial {n + 1}/{trials}: {trial.signal} at {trial.moment}"
                f"{' + postgresql restart' if trial.pg_restart else ''}, job {trial.job_id} "
                f"({trial.job_kind}), exit {trial.exit_code} in {trial.exit_s:.1f} s",
                flush=True,
            )
        drain(cp, timeout=900)
        out = figures(cp)
    finally:
        cp.db.dispose()
        stop_service(service)
        if pg is not None:
            postgres.stop_server(pg, remove=not keep)
        if not keep:
            shutil.rmtree(base, ignore_errors=True)
    out |= {"wall_s": time.time() - started, "seed": seed, "lease_s": LEASE_S}
    out |= {"stop_grace_s": STOP_GRACE_S, "data_dir": str(base) if keep else None}
    return out


def headline(f: dict[str, Any]) -> str:
    q, r = f["requeue_s"], f["resume_s"]
    return (
        f"{f['backend']}: {f['trials']} stops ({f['stops']}), {f['postgresql_restarts']} "
        f"PostgreSQL restarts; {f['jobs']} jobs, {f['jobs_succeeded']} succeeded, "
        f"{len(f['jobs_failed'])} failed, {len(f['jobs_lost'])} lost, "
        f"{len(f['jobs_run_after_success'])} run after success, "
        f"{len(f['iterations_redone_past_a_checkpoint'])} iterations redone past a checkpoint; "
        f"{len(f['studies_failed'])}/{f['studies']} studies failed; "
        f"{len(f['crashes_counted_for_a_sigterm'])} crashes for a SIGTERM, "
        f"{f['fatal_errors']} fatal errors; back in the queue median/max SIGTERM "
        f"{_s(q['SIGTERM']['median'])}/{_s(q['SIGTERM']['max'])}, SIGKILL "
        f"{_s(q['SIGKILL']['median'])}/{_s(q['SIGKILL']['max'])}; running again SIGTERM "
        f"{_s(r['SIGTERM']['median'])}/{_s(r['SIGTERM']['max'])}, SIGKILL "
        f"{_s(r['SIGKILL']['median'])}/{_s(r['SIGKILL']['max'])}"
    )


def _s(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f} s"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--trials", type=int, default=120, help="stops per backend")
    p.add_argument("--backend", choices=["sqlite", "postgresql", "both"], default="both")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None, help="also store the figures here")
    p.add_argument("--keep", action="store_true", help="keep the data dirs (logs) for a look")
    p.add_argument("--moments", default=",".join(MOMENTS), metavar="M,...", help="only these")
    p.add_argument("--signals", default="SIGTERM,SIGKILL", metavar="S,...", help="only these")
    args = p.parse_args(argv)
    if args.trials < 1:
        p.error("--trials: must be at least 1")
    only = {"moments": tuple(args.moments.split(",")), "signals": tuple(args.signals.split(","))}
    for flag, given, known in (
        ("--moments", only["moments"], MOMENTS),
        ("--signals", only["signals"], ("SIGTERM", "SIGKILL")),
    ):
        if unknown := [x for x in given if x not in known]:
            p.error(f"{flag}: unknown {unknown}; known: {', '.join(known)}")
    backends = ["sqlite", "postgresql"] if args.backend == "both" else [args.backend]
    runs = [
        run_backend(b, args.trials, args.seed + i, args.keep, only) for i, b in enumerate(backends)
    ]
    for f in runs:
        print(headline(f))
    if args.json:
        doc = {
            "measured_at": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
            "cpu_count": os.cpu_count(),
            "command": "benchmarks/fault_campaign.py " + " ".join(argv or sys.argv[1:]),
            "backends": runs,
        }
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")
    bad = any(
        f["jobs_failed"]
        or f["jobs_lost"]
        or f["jobs_run_after_success"]
        or f["iterations_redone_past_a_checkpoint"]
        or f["studies_failed"]
        or f["crashes_counted_for_a_sigterm"]
        or f["fatal_errors"]
        for f in runs
    )
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
