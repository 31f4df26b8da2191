"""The herd loop (Algorithm 1): one trainer for none, rarl, rap, rolah and rolah-all.

Per iteration:
1. Adversary phase: one batched rollout of the agent against every member of
   the herd (`adversary_batch_size` steps each) estimates R(theta, phi_i); the
   adversaries the method selects (`herd.adversaries_to_update`) take a step
   on -r with those same trajectories (the paper's reuse).
2. Agent phase: a second batched rollout with the updated herd
   (`estimation_steps` each, plus the agent alone when tracked) re-estimates
   all m, and the method selects the adversaries the agent learns against
   (`herd.adversaries_for_agent`).
3. For rolah and rolah-all, as Algorithm 1 does, a fresh rollout against the
   selected worst-k (`batch_size / |I|` steps each) is the agent's batch
   (`agent_batch="fresh"`); training on the very rollouts that scored lowest
   would bias the batch toward unlucky windows. `agent_batch="reuse"` trains
   on the re-estimation rollouts instead (k * b_p fewer steps, biased). rarl
   and rap select without looking at the estimates, so their re-estimation
   rollouts are already a fresh batch.
4. The observation normalizer takes this iteration's observations.

`trpo_preset="rllab"` runs TRPO as rllab ran it for RARL, for the agent and
every adversary: rllab's optimizer settings (`optim.trpo_config`), a
`LinearFeatureBaseline` for every policy (fit by ridge here, when its batch is
built, as rllab's sampler does; the values for GAE are its predictions from
before the fit), raw observations (the normalizer stays the identity), and
every training collection starting each env from a reset (`fresh_start`).

R-hat is `estimators.estimate_return`: reward per step times the
Kaplan-Meier expected episode length, each member's hazard shrunk toward the
herd's pooled one (`herd_prior`, kept in checkpoints).

Env slots are fixed per adversary (group g owns env ids g*e .. g*e+e-1, the
agent alone owns the last group), so each adversary's episodes run on across
collections and iterations.

RAP (`rap_batch="shared"`, its default) runs as Vinitsky et al. do instead:
one collection of `batch_size` steps over m*e envs, each drawing its member
uniformly at every episode start (`DRAW_MEMBER`); each member learns from
the steps of its own episodes, the agent from the whole batch, and there is
no separate adversary phase (`_rap_iteration`). `rap_batch="slots"` keeps
the fixed slots and the two phases above.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from worker.rl.batches import (
    aged_batch,
    aged_member_batch,
    fit_baseline,
    subsample,
    torch_threads,
)
from worker.rl.checkpoint import CheckpointError, build_policy, load_checkpoint, save_checkpoint
from worker.rl.config import TrainConfig
from worker.rl.envs import ENV_SPECS, Task
from worker.rl.estimators import (
    HazardPrior,
    estimate_return,
    jackknife_error,
    member_jackknife_error,
    member_return,
    step_ages,
)
from worker.rl.herd import adversaries_for_agent, adversaries_to_update, herd_diagnostics
from worker.rl.networks import Critic, LinearFeatureBaseline, RunningNormalizer, ValueMLP
from worker.rl.optim import UpdateStats, make_optimizer
from worker.rl.parallel_updates import run_updates
from worker.rl.rollout import RolloutEngine, plan_slices
from worker.rl.trajectories import (
    DRAW_MEMBER,
    NO_ADVERSARY,
    CollectRequest,
    HerdWeights,
    Rollout,
)


@dataclass
class IterationMetrics:
    """One iteration's record: what the CLI prints, the service stores and the live view plots."""

    iteration: int
    env_steps: int
    """Env steps collected so far (all phases, all adversaries)."""
    agent_steps: int
    """Env steps the agent has learned from so far."""
    wall_time_s: float
    elapsed_s: float
    undisturbed_return: float | None
    """R-hat of the agent alone (None when not tracked)."""
    episode_return: float | None
    """Mean return of the agent-phase episodes that ended this iteration."""
    adversary_returns: list[float]
    """R-hat(theta, phi_i) for each adversary after its update (agent phase)."""
    adversary_returns_before: list[float]
    """R-hat(theta, phi_i) before the adversary update (adversary phase)."""
    adversary_return_errors: list[float | None]
    """Jackknife standard error of each agent-phase R-hat (over the member's envs)."""
    herd: dict[str, Any]
    """The herd's diagnostics (`herd.herd_diagnostics`): spread, near_min, rank stability."""
    agent_batch: str
    """fresh: the agent learned from new rollouts against the worst-k; reuse: from the
    re-estimation rollouts that chose them; none: no selection to bias (none, rarl, rap)."""
    adversary: dict[str, Any]
    """The adversary's preset, bodies and bound per axis (`TrainConfig.adversary_setting`)."""
    worst_k: list[int]
    worst_k_mean: float | None
    updated_adversaries: list[int]
    agent_adversaries: list[int]
    kl: float
    entropy: float
    policy_loss: float
    value_loss: float
    surrogate_gain: float
    adversary_kl: float | None
    collect_s: float
    update_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _before_member_draws(archive: dict[str, Any]) -> bool:
    """A rap checkpoint written before per-episode draws (no env state knows a member):
    its run used fixed slots, the default then."""
    config = archive["config"]
    states = archive["engine"].values()
    return config.method == "rap" and not any('"member"' in text for text in states)


def _check_draws(rollout: Rollout) -> None:
    """Members change only where an episode ends (what `member_batch`'s GAE relies on)."""
    assert rollout.members is not None and rollout.terminated is not None
    assert rollout.truncated is not None
    changed = rollout.members[1:] != rollout.members[:-1]
    ends = rollout.terminated[:-1] | rollout.truncated[:-1]
    if (changed & ~ends).any():
        raise RuntimeError("a herd member changed inside an episode")


class HerdTrainer:
    """Trains an agent against a herd of adversaries; `run_iteration` is one pass of Algorithm 1."""

    def __init__(self, config: TrainConfig, *, num_procs: int | None = None) -> None:
        self.config = config.validate()
        c = config
        spec = ENV_SPECS[c.env_id]
        self.bodies = c.bodies
        self.task = Task(spec)
        with torch.random.fork_rng():  # seeded initial weights, the caller's RNG untouched
            torch.manual_seed(c.seed)
            self.agent = build_policy(c)
            self.agent_value = self._critic()
            self.herd = [build_policy(c, adversary=True) for _ in range(c.n_adversaries)]
            self.herd_values = [self._critic() for _ in self.herd]
        self.agent_opt = make_optimizer(c.optimizer, self.agent, self.agent_value, c, c.seed)
        self.herd_opts = [
            make_optimizer(c.optimizer, p, v, c, c.seed + 1 + i)
            for i, (p, v) in enumerate(zip(self.herd, self.herd_values, strict=True))
        ]
        self.normalizer = (
            RunningNormalizer.identity(self.task.obs_dim)
            if c.rllab
            else RunningNormalizer(self.task.obs_dim)
        )
        self.rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([c.seed, 1])))
        self.iteration = 0
        self.env_steps = 0
        self.agent_steps = 0
        self.elapsed_s = 0.0
        self.herd_prior = HazardPrior(c.horizon)
        """The herd's pooled hazard by episode age (worker/rl/estimators.py)."""
        self.alone_prior = HazardPrior(c.horizon)
        procs = c.num_procs if num_procs is None else num_procs
        bound = c.force_bound
        self.engine = RolloutEngine(c.env_id, self.bodies, bound, procs)
        # The rollout processes idle during updates: the updates may use their cores.
        self.update_threads = self.engine.num_procs

    def _critic(self) -> Critic:
        """A policy's value function: rllab's linear baseline under trpo_preset rllab."""
        c = self.config
        if c.rllab:
            return LinearFeatureBaseline(self.task.obs_dim)
        return ValueMLP(self.task.obs_dim, c.hidden_sizes)

    # -- env layout ---------------------------------------------------------

    @property
    def m(self) -> int:
        return len(self.herd)

    def group_envs(self, group: int) -> np.ndarray:
        """Env ids of an adversary's group; group m is the agent alone."""
        e = self.config.envs_per_adversary
        return np.arange(group * e, (group + 1) * e)

    def _request(self, groups: list[int], steps_per_group: int) -> CollectRequest:
        e = self.config.envs_per_adversary
        ids = np.concatenate([self.group_envs(g) for g in groups])
        adversary = np.array([NO_ADVERSARY if g == self.m else g for g in groups]).repeat(e)
        return CollectRequest(
            adversary=adversary,
            seed=self.config.seed,
            n_steps=math.ceil(steps_per_group / e),
            horizon=self.config.horizon,
            env_ids=ids,
            fresh_start=self.config.rllab,
        )

    def _agent_phase_groups(self) -> list[int]:
        groups = list(range(self.m))
        if self.m == 0 or self.config.track_undisturbed:
            groups.append(self.m)
        return groups

    def _layout(self) -> list[np.ndarray]:
        if self._rap_shared():
            return self._rap_layout()
        req = self._request(self._agent_phase_groups(), 1)
        return [req.ids()[s] for s in plan_slices(req.adversary, self.engine.num_procs)]

    @staticmethod
    def _columns(req: CollectRequest, group_ids: np.ndarray) -> np.ndarray:
        return np.flatnonzero(np.isin(req.ids(), group_ids))

    # -- one iteration --------------------------------------------------------

    def run_iteration(self) -> IterationMetrics:
        start = time.perf_counter()
        timings = {"collect": 0.0, "update": 0.0}
        observations: list[np.ndarray] = []
        if self._rap_shared():
            metrics = self._rap_iteration(timings, observations)
        else:
            before, updated, adv_stats = self._adversary_phase(timings, observations)
            metrics = self._agent_phase(timings, observations, before, updated, adv_stats)
        if not self.config.rllab:  # rllab's policies see raw observations
            for obs in observations:
                self.normalizer.update(obs)
        self.iteration += 1
        metrics.wall_time_s = time.perf_counter() - start
        self.elapsed_s += metrics.wall_time_s
        metrics.elapsed_s = self.elapsed_s
        return metrics

    def _collect(self, req: CollectRequest, timings: dict[str, float]) -> Rollout:
        t = time.perf_counter()
        weights = HerdWeights.pack(self.normalizer, self.agent, self.herd)
        rollout = self.engine.collect(req, weights)
        timings["collect"] += time.perf_counter() - t
        self.env_steps += rollout.n_steps
        return rollout

    def _adversary_phase(
        self, timings: dict[str, float], observations: list[np.ndarray]
    ) -> tuple[list[float], list[int], list[UpdateStats]]:
        if self.m == 0:
            return [], [], []
        c = self.config
        req = self._request(list(range(self.m)), c.adversary_batch_size)
        rollout = self._collect(req, timings)
        assert rollout.obs is not None and rollout.adversary_actions is not None
        observations.append(rollout.obs.reshape(-1, self.task.obs_dim))
        cols = [self._columns(req, self.group_envs(g)) for g in range(self.m)]
        before, _ = self._estimates(rollout, cols)
        updated = adversaries_to_update(c.method, before, c.k)
        t = time.perf_counter()
        parts = {j: rollout.select(cols[j]) for j in updated}
        stats = run_updates(
            [functools.partial(self._update_adversary, j, parts[j]) for j in updated],
            self.update_threads,
        )
        timings["update"] += time.perf_counter() - t
        return before, updated, stats

    def _update_adversary(self, j: int, part: Rollout) -> UpdateStats:
        c = self.config
        assert part.adversary_actions is not None
        batch, ages = aged_batch(
            part, part.adversary_actions, self.herd_values[j], -1.0, c.gamma, c.gae_lambda
        )
        fit_baseline(self.herd_values[j], batch, ages)
        return self.herd_opts[j].update(batch)

    def _estimates(
        self, rollout: Rollout, cols: list[np.ndarray]
    ) -> tuple[list[float], list[float | None]]:
        """R-hat and its standard error per member; the herd prior takes the collection first."""
        assert rollout.terminated is not None
        herd_cols = np.concatenate(cols)
        ages = step_ages(rollout, herd_cols)
        self.herd_prior.observe(ages, rollout.terminated[:, herd_cols])
        H, prior, offset = self.config.horizon, self.herd_prior, 0
        values: list[float] = []
        errors: list[float | None] = []
        for ix in cols:
            a = ages[:, offset : offset + len(ix)]
            offset += len(ix)
            values.append(estimate_return(rollout, ix, H, prior, a))
            errors.append(jackknife_error(rollout, ix, H, prior, a))
        return values, errors

    def _alone_estimate(self, rollout: Rollout, ix: np.ndarray) -> float:
        assert rollout.terminated is not None
        ages = step_ages(rollout, ix)
        self.alone_prior.observe(ages, rollout.terminated[:, ix])
        return estimate_return(rollout, ix, self.config.horizon, self.alone_prior, ages)

    def _fresh_batch(self, chosen: list[int]) -> bool:
        """Whether the agent needs new rollouts: the worst-k were chosen on the ones at hand."""
        c = self.config
        return bool(chosen) and c.method in ("rolah", "rolah-all") and c.agent_batch == "fresh"

    def _agent_rollout(
        self, timings: dict[str, float], chosen: list[int], rollout: Rollout, req: CollectRequest
    ) -> Rollout:
        """The agent's batch: fresh rollouts against the chosen (Algorithm 1), or the ones used."""
        if self._fresh_batch(chosen):
            fresh = self._request(chosen, math.ceil(self.config.batch_size / len(chosen)))
            return self._collect(fresh, timings)
        groups = chosen or [self.m]
        return rollout.select(
            np.concatenate([self._columns(req, self.group_envs(g)) for g in groups])
        )

    def _agent_phase(
        self,
        timings: dict[str, float],
        observations: list[np.ndarray],
        before: list[float],
        updated: list[int],
        adv_stats: list[UpdateStats],
    ) -> IterationMetrics:
        c = self.config
        steps = c.batch_size if self.m == 0 else c.estimation_steps
        req = self._request(self._agent_phase_groups(), steps)
        rollout = self._collect(req, timings)
        assert rollout.obs is not None
        observations.append(rollout.obs.reshape(-1, self.task.obs_dim))
        cols = [self._columns(req, self.group_envs(g)) for g in range(self.m + 1)]
        after, errors = self._estimates(rollout, cols[: self.m]) if self.m else ([], [])
        chosen = adversaries_for_agent(c.method, after, c.k)
        part = self._agent_rollout(timings, chosen, rollout, req)
        if self._fresh_batch(chosen):  # the fresh rollout's states count for the normalizer
            assert part.obs is not None
            observations.append(part.obs.reshape(-1, self.task.obs_dim))
        stats, n_samples = self._update_agent(part, timings)
        self.agent_steps += n_samples
        tracked = self.m == 0 or c.track_undisturbed
        undisturbed = self._alone_estimate(rollout, cols[self.m]) if tracked else None
        ended = part.completed_returns()
        worst_k = chosen if c.method in ("rolah", "rolah-all") else []
        return self._metrics(
            stats,
            adv_stats,
            timings,
            ended,
            undisturbed_return=undisturbed,
            adversary_returns=after,
            adversary_returns_before=before,
            adversary_return_errors=errors,
            herd=herd_diagnostics(before, after, c.k) if c.method != "none" else {},
            agent_batch=c.agent_batch if worst_k else "none",
            worst_k=worst_k,
            worst_k_mean=float(np.mean([after[i] for i in worst_k])) if worst_k else None,
            updated_adversaries=updated,
            agent_adversaries=chosen,
        )

    def _update_agent(self, part: Rollout, timings: dict[str, float]) -> tuple[UpdateStats, int]:
        c = self.config
        t = time.perf_counter()
        assert part.agent_actions is not None
        batch, ages = aged_batch(
            part, part.agent_actions, self.agent_value, 1.0, c.gamma, c.gae_lambda
        )
        if c.method == "rap":
            batch, ages = subsample(batch, ages, c.batch_size, self.rng)
        fit_baseline(self.agent_value, batch, ages)
        with torch_threads(self.update_threads):
            stats = self.agent_opt.update(batch)
        timings["update"] += time.perf_counter() - t
        return stats, len(batch.obs)

    # -- RAP's shared batch -----------------------------------------------------

    def _rap_shared(self) -> bool:
        """RAP as RAP does it: one shared batch, each env's member drawn per episode."""
        c = self.config
        return c.method == "rap" and c.rap_batch == "shared"

    def _rap_request(self) -> CollectRequest:
        """m*e envs (ids 0 .. m*e-1), each drawing its member per episode: `batch_size` steps
        in all (rounded up to a multiple of m*e)."""
        c = self.config
        n = self.m * c.envs_per_adversary
        return CollectRequest(
            adversary=np.full(n, DRAW_MEMBER),
            seed=c.seed,
            n_steps=math.ceil(c.batch_size / n),
            horizon=c.horizon,
            env_ids=np.arange(n),
            fresh_start=c.rllab,
        )

    def _rap_layout(self) -> list[np.ndarray]:
        """Env ids per process as the engine deals them: the shared batch's, then the agent
        alone's (its own collection)."""
        reqs = [self._rap_request()]
        if self.config.track_undisturbed:
            reqs.append(self._request([self.m], 1))
        slices: list[list[int]] = [[] for _ in range(self.engine.num_procs)]
        for req in reqs:
            for p, envs in enumerate(plan_slices(req.adversary, self.engine.num_procs)):
                slices[p].extend(int(i) for i in req.ids()[envs])
        return [np.array(s, np.int64) for s in slices]

    def _rap_iteration(
        self, timings: dict[str, float], observations: list[np.ndarray]
    ) -> IterationMetrics:
        """One RAP iteration: collect the shared batch (and the agent alone, when tracked),
        estimate each member on its steps, update every member that acted on its steps and
        the agent on the whole batch."""
        c = self.config
        rollout = self._collect(self._rap_request(), timings)
        assert rollout.obs is not None and rollout.members is not None
        assert rollout.agent_actions is not None
        observations.append(rollout.obs.reshape(-1, self.task.obs_dim))
        _check_draws(rollout)
        undisturbed = None
        if c.track_undisturbed:
            alone = self._collect(self._request([self.m], c.estimation_steps), timings)
            assert alone.obs is not None
            observations.append(alone.obs.reshape(-1, self.task.obs_dim))
            undisturbed = self._alone_estimate(alone, np.arange(len(alone.adversary)))
        returns, errors = self._member_estimates(rollout)
        counts = np.bincount(rollout.members.reshape(-1), minlength=self.m)
        acted = [int(j) for j in np.flatnonzero(counts)]
        t = time.perf_counter()
        batch, ages = aged_batch(
            rollout, rollout.agent_actions, self.agent_value, 1.0, c.gamma, c.gae_lambda
        )

        def update_agent() -> UpdateStats:
            fit_baseline(self.agent_value, batch, ages)
            return self.agent_opt.update(batch)

        updates: list[Callable[[], UpdateStats]] = [
            functools.partial(self._update_member, rollout, j) for j in acted
        ]
        *adv_stats, stats = run_updates([*updates, update_agent], self.update_threads)
        timings["update"] += time.perf_counter() - t
        self.agent_steps += len(batch.obs)
        ended = rollout.completed_returns()
        return self._metrics(
            stats,
            adv_stats,
            timings,
            ended,
            undisturbed_return=undisturbed,
            adversary_returns=returns,
            adversary_returns_before=list(returns),  # one batch: taken before the updates
            adversary_return_errors=errors,
            herd=herd_diagnostics([], returns, c.k),  # one ranking: no rank stability
            agent_batch="none",
            worst_k=[],
            worst_k_mean=None,
            updated_adversaries=acted,
            agent_adversaries=list(range(self.m)),
            extra={"rap_batch": "shared", "member_steps": counts.tolist()},
        )

    def _update_member(self, rollout: Rollout, j: int) -> UpdateStats:
        c = self.config
        batch, ages = aged_member_batch(rollout, j, self.herd_values[j], c.gamma, c.gae_lambda)
        fit_baseline(self.herd_values[j], batch, ages)
        return self.herd_opts[j].update(batch)

    def _member_estimates(self, rollout: Rollout) -> tuple[list[float], list[float | None]]:
        """Each member's R-hat on the steps it acted on (`estimators.member_return`), shrunk
        toward the herd prior, which takes the batch first. A member that acted on no step
        gets the whole batch's estimate (what the shrinkage gives with no data of its own)
        and no error."""
        assert rollout.terminated is not None
        H, prior = self.config.horizon, self.herd_prior
        ages = step_ages(rollout)
        prior.observe(ages, rollout.terminated)
        pooled = estimate_return(rollout, np.arange(len(rollout.adversary)), H, prior, ages)
        values: list[float] = []
        errors: list[float | None] = []
        for j in range(self.m):
            value = member_return(rollout, j, H, prior, ages)
            values.append(pooled if value is None else value)
            errors.append(
                None if value is None else member_jackknife_error(rollout, j, H, prior, ages)
            )
        return values, errors

    def _metrics(
        self,
        stats: UpdateStats,
        adv_stats: list[UpdateStats],
        timings: dict[str, float],
        ended: list[float],
        **fields: Any,
    ) -> IterationMetrics:
        """The iteration's record: what every method fills alike, and its own `fields`."""
        return IterationMetrics(
            iteration=self.iteration + 1,
            env_steps=self.env_steps,
            agent_steps=self.agent_steps,
            wall_time_s=0.0,
            elapsed_s=0.0,
            episode_return=float(np.mean(ended)) if ended else None,
            adversary=self.config.adversary_setting(),
            kl=stats.kl,
            entropy=stats.entropy,
            policy_loss=stats.policy_loss,
            value_loss=stats.value_loss,
            surrogate_gain=stats.surrogate_gain,
            adversary_kl=float(np.mean([s.kl for s in adv_stats])) if adv_stats else None,
            collect_s=timings["collect"],
            update_s=timings["update"],
            **fields,
        )

    # -- checkpoints ------------------------------------------------------------

    def state(self) -> dict[str, Any]:
        return {
            "config": json.dumps(self.config.to_dict()),
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "agent_steps": self.agent_steps,
            "elapsed_s": self.elapsed_s,
            "agent": self.agent.state_dict(),
            "agent_value": self.agent_value.state_dict(),
            "agent_optimizer": self.agent_opt.state_dict(),
            "herd": [p.state_dict() for p in self.herd],
            "herd_values": [v.state_dict() for v in self.herd_values],
            "herd_optimizers": [o.state_dict() for o in self.herd_opts],
            "normalizer": self.normalizer.state_dict(),
            "rng": json.dumps(self.rng.bit_generator.state),
            "engine": self.engine.state_dict(),
            "hazard_priors": json.dumps(
                {"herd": self.herd_prior.state_dict(), "alone": self.alone_prior.state_dict()}
            ),
        }

    def save_checkpoint(self, path: str) -> None:
        save_checkpoint(path, self.state())

    @classmethod
    def from_checkpoint(cls, path: str, *, num_procs: int | None = None) -> HerdTrainer:
        archive = load_checkpoint(path)
        if archive.get("slim"):
            raise CheckpointError(f"{path}: a slimmed checkpoint (evaluation only) cannot resume")
        if _before_member_draws(archive):  # rap ran on fixed slots then: go on so
            archive["config"] = dataclasses.replace(archive["config"], rap_batch="slots")
        trainer = cls(archive["config"], num_procs=num_procs)
        trainer.load_state(archive)
        return trainer

    def load_state(self, archive: dict[str, Any]) -> None:
        self.iteration = int(archive["iteration"])
        self.env_steps = int(archive["env_steps"])
        self.agent_steps = int(archive["agent_steps"])
        self.elapsed_s = float(archive["elapsed_s"])
        self.agent.load_state_dict(archive["agent"])
        self.agent_value.load_state_dict(archive["agent_value"])
        self.agent_opt.load_state_dict(archive["agent_optimizer"])
        for modules, states in (
            (self.herd, archive["herd"]),
            (self.herd_values, archive["herd_values"]),
            (self.herd_opts, archive["herd_optimizers"]),
        ):
            for module, state in zip(modules, states, strict=True):
                module.load_state_dict(state)
        self.normalizer.load_state_dict(archive["normalizer"])
        self.rng.bit_generator.state = json.loads(archive["rng"])
        if "hazard_priors" in archive:  # absent in checkpoints written before the KM R-hat
            priors = json.loads(archive["hazard_priors"])
            self.herd_prior.load_state_dict(priors["herd"])
            self.alone_prior.load_state_dict(priors["alone"])
        self.engine.load_state_dict(archive["engine"], self._layout())

    def close(self, abort: bool = False) -> None:
        self.engine.close(abort)

    def __enter__(self) -> HerdTrainer:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(abort=exc_type is not None)  # a cancel or an error: stop the processes now
