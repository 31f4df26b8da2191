"""The batched rollout engine: stacked herd forward, determinism across processes, estimates,
collections longer than a noise window."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from worker.rl import stepping
from worker.rl.estimators import renewal_ratio
from worker.rl.networks import GaussianMLPPolicy, RunningNormalizer
from worker.rl.rollout import LocalEngine, ProcessEngine, RolloutEngine, plan_slices
from worker.rl.trajectories import (
    DRAW_MEMBER,
    NO_ADVERSARY,
    RANDOM_ADVERSARY,
    CollectRequest,
    HerdWeights,
    Rollout,
    concat_rollouts,
)


def _weights(m: int = 3, hidden: tuple[int, ...] = (32, 32)) -> tuple:
    torch.manual_seed(0)
    agent = GaussianMLPPolicy(11, 3, hidden)
    herd = [GaussianMLPPolicy(11, 2, hidden, init_log_std=-1.0) for _ in range(m)]
    for p in herd:  # make the adversaries' outputs large and distinct
        last = p.layers[-1]
        assert isinstance(last, torch.nn.Linear)
        torch.nn.init.normal_(last.weight, std=0.5)
    return agent, herd, HerdWeights.pack(RunningNormalizer(11), agent, herd)


def test_each_env_reads_its_own_adversary_from_the_stacked_forward() -> None:
    agent, herd, w = _weights()
    adversary = np.array([0, 0, 1, 1, 2, 2, NO_ADVERSARY, NO_ADVERSARY])
    req = CollectRequest(adversary=adversary, seed=0, n_steps=5, adversary_deterministic=True)
    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        r = engine.collect(req, w)
    assert r.obs is not None and r.adversary_actions is not None
    obs = torch.from_numpy(r.normalized(r.obs))
    for env, a in enumerate(adversary):
        got = r.adversary_actions[:, env]
        if a == NO_ADVERSARY:
            continue
        with torch.no_grad():
            expected = herd[a].mean(obs[:, env]).numpy()
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)
    assert not np.allclose(r.adversary_actions[:, 0], r.adversary_actions[:, 2])


def _two_collections(procs: int, w: HerdWeights, adversary: np.ndarray) -> tuple:
    with RolloutEngine("Hopper-v5", num_procs=procs) as engine:
        assert isinstance(engine, ProcessEngine if procs > 1 else LocalEngine)
        first = engine.collect(CollectRequest(adversary=adversary, seed=3, n_steps=40), w)
        second = engine.collect(CollectRequest(adversary=adversary, seed=3, n_steps=40), w)
        return first, second, engine.state_dict()


@pytest.mark.slow  # about 5 s; CI runs it (-m "slow or not slow")
def test_collections_are_deterministic_and_split_over_processes_alike() -> None:
    _, _, w = _weights()
    adversary = np.repeat(np.array([0, 1, 2, NO_ADVERSARY]), 2)
    a1, a2, sa = _two_collections(2, w, adversary)
    b1, b2, sb = _two_collections(2, w, adversary)
    for x, y in ((a1, b1), (a2, b2)):
        assert x.obs is not None and y.obs is not None
        assert np.array_equal(x.obs, y.obs) and np.array_equal(x.rewards, y.rewards)
    assert sa == sb
    # One process instead of two: the same envs (seeded per env id), the same
    # first step; later steps agree up to float rounding of differently
    # shaped matrix products, which chaotic contacts then amplify.
    c1, _, _ = _two_collections(1, w, adversary)
    assert c1.obs is not None and a1.obs is not None
    assert np.array_equal(c1.obs[0], a1.obs[0])
    np.testing.assert_allclose(c1.agent_actions[0], a1.agent_actions[0], rtol=1e-4, atol=1e-5)


def _cheetah_agent() -> HerdWeights:
    torch.manual_seed(0)
    agent = GaussianMLPPolicy(17, 6, (16,), init_log_std=-5.0)
    return HerdWeights.pack(RunningNormalizer(17), agent, [])


def test_training_episodes_run_on_across_collections() -> None:
    w = _cheetah_agent()  # HalfCheetah never terminates
    req = CollectRequest(adversary=np.array([NO_ADVERSARY]), seed=1, n_steps=3, horizon=1000)
    with RolloutEngine("HalfCheetah-v5", num_procs=1) as engine:
        first = engine.collect(req, w)
        second = engine.collect(req, w)
    assert first.final_obs is not None and second.obs is not None
    assert second.rewards is not None
    # the next collection starts where the last one was cut, same episode
    np.testing.assert_array_equal(second.obs[0, 0], first.final_obs[-1, 0])
    assert first.partial_lengths[0] == 3 and second.partial_lengths[0] == 6
    assert second.partial_returns[0] == pytest.approx(
        first.partial_returns[0] + second.rewards[:, 0].sum()
    )


def test_horizon_truncates_and_evaluation_runs_whole_episodes() -> None:
    w = _cheetah_agent()
    adversary = np.full(3, NO_ADVERSARY)
    with RolloutEngine("HalfCheetah-v5", num_procs=1) as engine:
        r = engine.collect(CollectRequest(adversary=adversary, seed=0, n_steps=25, horizon=10), w)
        ev = engine.collect(
            CollectRequest(adversary=adversary, seed=0, n_episodes=2, horizon=7, record=False), w
        )
    assert r.truncated is not None
    assert r.truncated[9].all() and r.truncated[19].all() and not r.truncated[24].any()
    assert [len(x) for x in r.episode_returns] == [2, 2, 2]
    assert ev.episode_lengths == [[7, 7], [7, 7], [7, 7]]


def _toy(rewards: np.ndarray, terminated: np.ndarray, truncated: np.ndarray) -> Rollout:
    n = rewards.shape[1]
    return Rollout(
        adversary=np.zeros(n, int),
        episode_returns=[[] for _ in range(n)],
        episode_lengths=[[] for _ in range(n)],
        partial_returns=np.zeros(n),
        partial_lengths=np.zeros(n, int),
        rewards=rewards,
        terminated=terminated,
        truncated=truncated,
    )


def test_the_old_renewal_ratio_is_reward_per_ended_episode() -> None:
    rewards = np.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0], [1.0, 2.0]])
    terminated = np.zeros((4, 2), bool)
    terminated[1, 0] = True  # env 0 ends once; env 1 never ends
    r = _toy(rewards, terminated, np.zeros((4, 2), bool))
    # 12 reward over 1 ended episode
    assert renewal_ratio(r, np.array([0, 1]), horizon=100) == pytest.approx(12.0)
    # env 1 alone: no episode ended in 4 steps -> reward rate 2.0 times H
    assert renewal_ratio(r, np.array([1]), horizon=100) == pytest.approx(200.0)


def test_members_travel_through_select_and_concat() -> None:
    a = _toy(np.ones((3, 2)), np.zeros((3, 2), bool), np.zeros((3, 2), bool))
    b = _toy(np.ones((2, 1)), np.zeros((2, 1), bool), np.zeros((2, 1), bool))
    a.members = np.array([[0, 2], [0, 2], [1, 2]])
    b.members = np.array([[1], [1]])
    joined = concat_rollouts([a, b])
    assert joined.members is not None
    # the shorter part is padded with NO_ADVERSARY, never with a member's index
    np.testing.assert_array_equal(joined.members[:, 2], [1, 1, NO_ADVERSARY])
    picked = joined.select(np.array([2, 0]))
    assert picked.members is not None
    np.testing.assert_array_equal(picked.members, [[1, 0], [1, 0], [NO_ADVERSARY, 1]])


def test_fixed_envs_record_their_adversary_code_as_member() -> None:
    _, _, w = _weights()
    adversary = np.array([0, 1, 2, RANDOM_ADVERSARY, NO_ADVERSARY])
    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        r = engine.collect(CollectRequest(adversary=adversary, seed=0, n_steps=4), w)
    assert r.members is not None
    np.testing.assert_array_equal(r.members, np.tile(adversary, (4, 1)))


@pytest.mark.slow
def test_member_draws_are_the_same_however_the_envs_are_split() -> None:
    """Draws are seeded per env id: two processes draw the members as one does, and the
    process engine's concat carries the members back in request order."""
    _, _, w = _weights()
    adversary = np.full(6, DRAW_MEMBER)
    req = CollectRequest(adversary=adversary, seed=3, n_steps=5, horizon=3)
    with RolloutEngine("Hopper-v5", num_procs=1) as one:
        a = one.collect(req, w)
    with RolloutEngine("Hopper-v5", num_procs=2) as two:
        b = two.collect(req, w)
    assert a.members is not None and b.members is not None
    np.testing.assert_array_equal(a.members, b.members)  # episodes of 3 steps: cut at H alike


def test_plan_slices_deals_every_adversary_evenly() -> None:
    adversary = np.array([0, 0, 1, 1, NO_ADVERSARY, NO_ADVERSARY, 2, 2])
    slices = plan_slices(adversary, 2)
    for s in slices:
        assert list(adversary[s]) == [0, 1, 2, NO_ADVERSARY]
    assert sorted(np.concatenate(slices).tolist()) == list(range(8))


def test_noise_windows_continue_each_envs_generator(monkeypatch: pytest.MonkeyPatch) -> None:
    """Past a window, the next one is drawn where the generator stands: one collection of 20
    steps in windows of 7 is three persistent collections of 7, 7 and 6 steps, step for step
    (only the bootstrap observations at the cuts differ)."""
    monkeypatch.setattr(stepping, "NOISE_WINDOW", 7)
    _, _, w = _weights(m=2)
    adversary = np.array([0, 0, 1, RANDOM_ADVERSARY, NO_ADVERSARY])

    def request(n_steps: int) -> CollectRequest:
        return CollectRequest(
            adversary=adversary, seed=4, n_steps=n_steps, horizon=5, action_noise=0.1
        )

    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        whole = engine.collect(request(20), w)
    with RolloutEngine("Hopper-v5", num_procs=1) as engine:
        parts = [engine.collect(request(n), w) for n in (7, 7, 6)]
    fields = ["obs", "agent_actions", "adversary_actions", "rewards", "terminated", "truncated"]
    for f in fields:
        joined = np.concatenate([getattr(p, f) for p in parts])
        np.testing.assert_array_equal(getattr(whole, f), joined, err_msg=f)
    assert whole.final_obs is not None
    joined = np.concatenate([p.final_obs for p in parts])
    uncut = np.setdiff1d(np.arange(20), [6, 13])
    np.testing.assert_array_equal(whole.final_obs[uncut], joined[uncut])
    for e in range(len(adversary)):
        assert whole.episode_returns[e] == [r for p in parts for r in p.episode_returns[e]]
    np.testing.assert_array_equal(whole.partial_returns, parts[-1].partial_returns)


@pytest.mark.slow
def test_a_collection_may_run_past_the_noise_window() -> None:
    """More steps per env than one window holds (validation allows it): about 8 s."""
    w = _cheetah_agent()
    n_steps = stepping.NOISE_WINDOW + 1
    req = CollectRequest(
        adversary=np.array([NO_ADVERSARY]), seed=2, n_steps=n_steps, horizon=5, record=False
    )
    with RolloutEngine("HalfCheetah-v5", num_procs=1) as engine:
        r = engine.collect(req, w)
    assert r.episode_lengths[0] == [5] * (n_steps // 5)
    assert r.partial_lengths[0] == n_steps % 5


def test_an_interrupted_collection_closes_its_processes_at_once() -> None:
    """A forced cancel raises inside `collect`; the processes, still stepping, are killed."""
    import signal
    import time

    def interrupt(_signum: int, _frame: object) -> None:
        raise TimeoutError("cancel")

    old = signal.signal(signal.SIGALRM, interrupt)
    engine = RolloutEngine("HalfCheetah-v5", num_procs=2)
    req = CollectRequest(adversary=np.full(2, NO_ADVERSARY), seed=0, n_steps=500_000)
    try:
        signal.setitimer(signal.ITIMER_REAL, 3.0)
        with pytest.raises(TimeoutError):
            engine.collect(req, _cheetah_agent())
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        start = time.monotonic()
        engine.close()
    assert time.monotonic() - start < 2.0  # not the 5 s join per process of a polite stop


def test_an_engine_left_by_an_exception_kills_its_processes_still_starting_up() -> None:
    """A cancel right after the engine starts: its processes, still importing (seconds under
    load), would read a polite stop only once started (or be killed after a 5 s join each),
    so the `with` left by an exception kills them at once."""
    import signal
    import time

    engine = ProcessEngine("HalfCheetah-v5", num_procs=2)
    aborted = list(engine._procs)
    with pytest.raises(TimeoutError), engine:
        start = time.monotonic()
        raise TimeoutError("cancel")
    assert time.monotonic() - start < 2.0
    assert [p.exitcode for p in aborted] == [-signal.SIGKILL, -signal.SIGKILL]
