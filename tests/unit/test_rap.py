"""RAP as RAP does it: per-episode member draws in the engine, one shared batch in the trainer
(docs/rl-core.md, "RAP's shared batch")."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.helpers.configs import tiny_config
from tests.helpers.learning import assert_learns, learning_config
from worker.rl import stepping
from worker.rl.batches import member_batch, policy_batch
from worker.rl.checkpoint import save_checkpoint
from worker.rl.config import TrainConfig
from worker.rl.estimators import member_return
from worker.rl.networks import GaussianMLPPolicy, RunningNormalizer
from worker.rl.optim import PolicyBatch
from worker.rl.rollout import RolloutEngine
from worker.rl.trainer import HerdTrainer
from worker.rl.trajectories import DRAW_MEMBER, NO_ADVERSARY, CollectRequest, HerdWeights, Rollout


def _herd(m: int, obs: int = 11, act: int = 3, log_stds: list[float] | None = None) -> tuple:
    torch.manual_seed(0)
    agent = GaussianMLPPolicy(obs, act, (16,))
    herd = [GaussianMLPPolicy(obs, 2, (16, 16), init_log_std=-1.0) for _ in range(m)]
    for i, p in enumerate(herd):  # large, distinct outputs
        last = p.layers[-1]
        assert isinstance(last, torch.nn.Linear)
        torch.nn.init.normal_(last.weight, std=0.5)
        if log_stds is not None:
            p.log_std.data.fill_(log_stds[i])
    return agent, herd, HerdWeights.pack(RunningNormalizer(obs), agent, herd)


def _episode_members(r: Rollout) -> list[int]:
    """The member of every episode (segment) the rollout holds, in env-major order."""
    assert r.members is not None and r.terminated is not None and r.truncated is not None
    ends = r.terminated | r.truncated
    starts = np.zeros_like(ends)
    starts[0] = True
    starts[1:] = ends[:-1]
    return [
        int(r.members[t, e]) for e in range(ends.shape[1]) for t in np.flatnonzero(starts[:, e])
    ]


def _draw_request(
    n: int, n_steps: int, horizon: int, adversary_deterministic: bool = False
) -> CollectRequest:
    return CollectRequest(
        adversary=np.full(n, DRAW_MEMBER),
        seed=7,
        n_steps=n_steps,
        horizon=horizon,
        adversary_deterministic=adversary_deterministic,
    )


# -- the engine ----------------------------------------------------------------


def test_per_episode_draws_are_uniform_over_the_herd() -> None:
    """HalfCheetah never terminates: with H = 3 every episode is 3 steps, 1,600 episodes over
    8 envs; the members' counts pass a chi-square test (df 3, critical value 16.27 at
    p = 0.001), and so does each env's share within frequency bounds."""
    m = 4
    _, _, w = _herd(m, obs=17, act=6)
    with RolloutEngine("HalfCheetah-v5", num_procs=1) as engine:
        r = engine.collect(_draw_request(8, 600, 3), w)
    members = np.array(_episode_members(r))
    assert len(members) == 8 * 200
    counts = np.bincount(members, minlength=m)
    expected = len(members) / m
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 16.27, counts
    assert r.members is not None
    per_env = np.array([np.bincount(r.members[::3, e], minlength=m) for e in range(8)])
    assert per_env.min() >= 25 and per_env.max() <= 75, per_env  # 50 expected, sd 6.1
    # the envs' draws are not one shared sequence
    assert not all(np.array_equal(r.members[:, 0], r.members[:, e]) for e in range(1, 8))


def test_a_member_never_changes_inside_an_episode_across_collections() -> None:
    _, _, w = _herd(3)
    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        first = engine.collect(_draw_request(6, 40, 25), w)
        second = engine.collect(_draw_request(6, 40, 25), w)
    for r in (first, second):
        assert r.members is not None and r.terminated is not None and r.truncated is not None
        ends = r.terminated | r.truncated
        changed = r.members[1:] != r.members[:-1]
        assert not (changed & ~ends[:-1]).any()
        assert ends.any() and changed.any()  # episodes did end, and members were redrawn
        assert set(np.unique(r.members)) <= {0, 1, 2}
    assert first.members is not None and second.members is not None
    assert first.terminated is not None and first.truncated is not None
    going_on = ~(first.terminated[-1] | first.truncated[-1])
    assert going_on.any()
    np.testing.assert_array_equal(second.members[0, going_on], first.members[-1, going_on])


def test_each_env_reads_its_drawn_members_output_and_noise() -> None:
    """The regrouped stacked forward gives each env its member's mean action; the noise is
    scaled by the std of the member in play."""
    stds = np.exp(np.array([-4.0, -1.0, 0.0]))
    _, herd, w = _herd(3, log_stds=np.log(stds).tolist())
    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        det = engine.collect(_draw_request(7, 30, 10, adversary_deterministic=True), w)
    assert det.obs is not None and det.members is not None and det.adversary_actions is not None
    obs = torch.from_numpy(det.normalized(det.obs))
    with torch.no_grad():
        means = torch.stack([p.mean(obs) for p in herd]).numpy()  # (m, T, E, 2)
    T, E = det.members.shape
    expected = means[det.members, np.arange(T)[:, None], np.arange(E)[None, :]]
    np.testing.assert_allclose(det.adversary_actions, expected, rtol=1e-5, atol=1e-5)
    assert len(np.unique(det.members)) == 3
    # the first step of 90 envs, with and without noise: same states, same draws
    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        sto = engine.collect(_draw_request(90, 1, 10), w)
    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        mean = engine.collect(_draw_request(90, 1, 10, adversary_deterministic=True), w)
    assert sto.members is not None and mean.members is not None
    assert sto.adversary_actions is not None and mean.adversary_actions is not None
    np.testing.assert_array_equal(sto.members, mean.members)
    unit = (sto.adversary_actions[0] - mean.adversary_actions[0]) / stds[sto.members[0]][:, None]
    for j in range(3):
        z = unit[sto.members[0] == j].ravel()
        assert len(z) >= 30 and 0.6 < z.std() < 1.5, (j, z.std())


def test_draws_and_noise_survive_checkpointed_engine_state() -> None:
    """A fresh engine loaded from the state continues exactly: members, actions, rewards."""
    _, _, w = _herd(3)
    req = _draw_request(4, 30, 12)
    with RolloutEngine("Hopper-v5", num_procs=1) as a:
        a.collect(req, w)
        state = a.state_dict()
        straight = a.collect(req, w)
    assert all(json.loads(s)["member"] in (0, 1, 2) for s in state.values())
    with RolloutEngine("Hopper-v5", num_procs=1) as b:
        b.load_state_dict(state)
        resumed = b.collect(req, w)
    for f in ("members", "obs", "adversary_actions", "rewards", "terminated"):
        np.testing.assert_array_equal(getattr(straight, f), getattr(resumed, f), err_msg=f)


def test_member_draws_do_not_depend_on_noise_windows(monkeypatch: pytest.MonkeyPatch) -> None:
    """The draws come from a generator of their own: one collection of 20 steps equals three
    of 7, 7 and 6 steps in windows of 7."""
    monkeypatch.setattr(stepping, "NOISE_WINDOW", 7)
    _, _, w = _herd(3)
    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        whole = engine.collect(_draw_request(3, 20, 4), w)
    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        parts = [engine.collect(_draw_request(3, n, 4), w) for n in (7, 7, 6)]
    for f in ("members", "adversary_actions", "rewards"):
        joined = np.concatenate([getattr(p, f) for p in parts])
        np.testing.assert_array_equal(getattr(whole, f), joined, err_msg=f)


def test_a_draw_needs_a_herd() -> None:
    torch.manual_seed(0)
    w = HerdWeights.pack(RunningNormalizer(11), GaussianMLPPolicy(11, 3, (8,)), [])
    with RolloutEngine("Hopper-v5", num_procs=1) as engine, pytest.raises(ValueError, match="herd"):
        engine.collect(_draw_request(2, 3, 10), w)


def test_member_return_uses_only_the_members_steps() -> None:
    n = 4
    rewards = np.tile(np.array([1.0, 2.0, 3.0, 4.0]), (6, 1))
    members = np.array([[0, 1, 0, 1]] * 6)
    r = Rollout(
        adversary=np.full(n, DRAW_MEMBER),
        episode_returns=[[] for _ in range(n)],
        episode_lengths=[[] for _ in range(n)],
        partial_returns=np.zeros(n),
        partial_lengths=np.full(n, 6),
        rewards=rewards,
        terminated=np.zeros((6, n), bool),
        truncated=np.zeros((6, n), bool),
        members=members,
    )
    # no member falls: E[L] = H, reward per step 2 for member 0 and 3 for member 1
    assert member_return(r, 0, horizon=50) == pytest.approx(100.0)
    assert member_return(r, 1, horizon=50) == pytest.approx(150.0)
    assert member_return(r, 2, horizon=50) is None


# -- the trainer ---------------------------------------------------------------


def tiny_rap(**kw: Any) -> TrainConfig:
    base = dict(herd_size=3, batch_size=300, adversary_batch_size=150, horizon=1000, seed=5)
    return tiny_config("rap", **{**base, "checkpoint_interval": 10, **kw})


def _time_slice(r: Rollout, t0: int, t1: int, e: int) -> Rollout:
    """Steps t0 .. t1-1 of env e, as a rollout of its own (the last step a cut)."""
    arrays = {
        f: getattr(r, f)[t0:t1, e : e + 1]
        for f in ("obs", "agent_actions", "adversary_actions", "rewards", "terminated")
    }
    arrays.update(
        truncated=r.truncated[t0:t1, e : e + 1].copy(),  # type: ignore[index]
        final_obs=r.final_obs[t0:t1, e : e + 1],  # type: ignore[index]
        members=r.members[t0:t1, e : e + 1],  # type: ignore[index]
    )
    return dataclasses.replace(r.select(np.array([e])), **arrays)


def test_member_gae_over_the_whole_batch_equals_gae_over_its_own_episodes() -> None:
    """GAE with member j's critic over every env that drew it, masked to j's steps, equals GAE
    computed on each of j's episode segments alone."""
    with HerdTrainer(tiny_rap(batch_size=600, horizon=30)) as trainer:
        trainer.run_iteration()  # a trained-once herd and normalizer
        weights = HerdWeights.pack(trainer.normalizer, trainer.agent, trainer.herd)
        rollout = trainer.engine.collect(trainer._rap_request(), weights)
        c = trainer.config
        assert rollout.members is not None
        for j in range(trainer.m):
            value_fn = trainer.herd_values[j]
            got = member_batch(rollout, j, value_fn, c.gamma, c.gae_lambda)
            pieces: list[PolicyBatch] = []
            for e in np.flatnonzero((rollout.members == j).any(axis=0)):
                mine = np.concatenate([[0], (rollout.members[:, e] == j).astype(int), [0]])
                edges = np.flatnonzero(np.diff(mine))
                for t0, t1 in zip(edges[0::2], edges[1::2], strict=True):
                    seg = _time_slice(rollout, int(t0), int(t1), int(e))
                    assert seg.adversary_actions is not None
                    pieces.append(
                        policy_batch(
                            seg, seg.adversary_actions, value_fn, -1.0, c.gamma, c.gae_lambda
                        )
                    )
            assert len(pieces) > 1
            # member_batch's rows are (t, e) row-major; the pieces are env-major: sort both
            want = PolicyBatch(*(torch.cat(t) for t in zip(*pieces, strict=True)))
            key_got = np.lexsort(got.obs.numpy().T[::-1])
            key_want = np.lexsort(want.obs.numpy().T[::-1])
            for a, b in zip(got, want, strict=True):
                torch.testing.assert_close(a[key_got], b[key_want], rtol=1e-5, atol=1e-5)


def test_each_member_learns_from_exactly_its_steps_of_one_shared_batch(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    with HerdTrainer(tiny_rap()) as trainer:
        rollouts: list[Rollout] = []
        collect = trainer._collect

        def spy_collect(req: CollectRequest, timings: dict[str, float]) -> Rollout:
            rollouts.append(collect(req, timings))
            return rollouts[-1]

        seen: dict[int, torch.Tensor] = {}
        for j, opt in enumerate(trainer.herd_opts):
            update = opt.update

            def spy(batch: PolicyBatch, j: int = j, update: Any = update) -> Any:
                seen[j] = batch.obs.clone()
                return update(batch)

            monkeypatch.setattr(opt, "update", spy)
        agent_update = trainer.agent_opt.update
        agent_rows: list[int] = []

        def spy_agent(batch: PolicyBatch) -> Any:
            agent_rows.append(len(batch.obs))
            return agent_update(batch)

        monkeypatch.setattr(trainer.agent_opt, "update", spy_agent)
        monkeypatch.setattr(trainer, "_collect", spy_collect)
        m = trainer.run_iteration()
    shared, alone = rollouts  # one shared batch, then the agent alone (tracked)
    assert shared.members is not None and shared.obs is not None
    assert set(shared.adversary.tolist()) == {DRAW_MEMBER}
    assert set(alone.adversary.tolist()) == {NO_ADVERSARY}
    c = trainer.config
    assert shared.n_steps == c.batch_size  # 6 envs x 50 steps, not m x adversary_batch_size
    for j in range(3):
        mask = shared.members == j
        if not mask.any():
            assert j not in seen
            continue
        np.testing.assert_array_equal(seen[j].numpy(), shared.normalized(shared.obs[mask]))
    assert sum(len(v) for v in seen.values()) == c.batch_size
    assert m.updated_adversaries == sorted(seen) and m.agent_adversaries == [0, 1, 2]
    assert agent_rows == [c.batch_size] and m.agent_steps == c.batch_size
    assert m.env_steps == c.batch_size + alone.n_steps
    assert m.extra["member_steps"] == np.bincount(shared.members.ravel(), minlength=3).tolist()


def test_metrics_keep_their_shape() -> None:
    with HerdTrainer(tiny_rap(herd_size=4)) as trainer:
        m = trainer.run_iteration()
    assert len(m.adversary_returns) == 4 and m.adversary_returns_before == m.adversary_returns
    assert len(m.adversary_return_errors) == 4
    assert all(np.isfinite(m.adversary_returns))
    assert m.worst_k == [] and m.agent_batch == "none" and m.extra["rap_batch"] == "shared"
    assert m.herd["rank_correlation"] is None and m.herd["near_min"] >= 1
    assert m.undisturbed_return is not None and m.adversary_kl is not None
    json.dumps(m.to_dict())


def test_a_member_without_steps_gets_the_batchs_estimate_and_no_update() -> None:
    """Ten envs, ten members, four steps: some members draw no episode in the iteration."""
    with HerdTrainer(tiny_rap(herd_size=10, worst_k=1, envs_per_adversary=1, batch_size=40)) as t:
        before = [p.state_dict()["log_std"].clone() for p in t.herd]
        m = t.run_iteration()
    idle = [j for j in range(10) if j not in m.updated_adversaries]
    assert idle and m.updated_adversaries
    assert len({m.adversary_returns[j] for j in idle}) == 1
    assert all(m.adversary_return_errors[j] is None for j in idle)
    for j in idle:
        assert torch.equal(t.herd[j].state_dict()["log_std"], before[j])


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_a_short_rap_run_learns() -> None:
    assert_learns(learning_config("rap", herd_size=3, envs_per_adversary=2))


def test_a_rap_checkpoint_from_before_the_draws_resumes_on_slots(tmp_path: Path) -> None:
    """Its run used fixed slots (the default then): resuming must not switch the algorithm."""
    with HerdTrainer(tiny_rap(rap_batch="slots")) as trainer:
        trainer.run_iteration()
        state = trainer.state()
    config = json.loads(state["config"])
    del config["rap_batch"]
    state["config"] = json.dumps(config)
    old = {}
    for env_id, text in state["engine"].items():
        d = json.loads(text)
        del d["member"], d["member_rng"]
        old[env_id] = json.dumps(d)
    state["engine"] = old
    save_checkpoint(str(tmp_path / "old.pt"), state)
    with HerdTrainer.from_checkpoint(str(tmp_path / "old.pt")) as resumed:
        assert resumed.config.rap_batch == "slots"
        assert resumed.run_iteration().extra == {}
    with HerdTrainer(tiny_rap()) as shared:
        shared.run_iteration()
        shared.save_checkpoint(str(tmp_path / "new.pt"))
    with HerdTrainer.from_checkpoint(str(tmp_path / "new.pt")) as resumed:
        assert resumed.config.rap_batch == "shared"
