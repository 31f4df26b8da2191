"""compute_gae against hand-computed values and its lambda = 0 / 1 limits."""

from __future__ import annotations

import numpy as np
import pytest

from worker.rl.advantages import compute_gae, discounted_sum

GAMMA, LAM = 0.9, 0.5  # gamma * lam = 0.45


def _example() -> dict[str, np.ndarray]:
    """T = 4 steps of 2 envs, time-major (T, E).

    env 0: an episode terminated at t=1 (its next value 9.0 must be ignored),
    then one cut at the end of the collection at t=3 (bootstrapped with 2.5).
    env 1: truncated at the horizon at t=2 (bootstrapped with 3.0), then an
    episode terminated at t=3 (next value 7.0 ignored).
    """
    col = np.column_stack
    return {
        "rewards": col([[1.0, 2.0, 3.0, 4.0], [0.0, 1.0, 0.0, 1.0]]),
        "values": col([[0.5, 1.0, 1.5, 2.0], [1.0, 1.0, 1.0, 1.0]]),
        "next_values": col([[1.0, 9.0, 2.0, 2.5], [1.0, 1.0, 3.0, 7.0]]),
        "terminated": col([[False, True, False, False], [False, False, False, True]]),
        "episode_end": col([[False, True, False, True], [False, False, True, True]]),
    }


def test_hand_computed_example() -> None:
    # env 0: deltas  t0: 1 + .9*1.0 - .5 = 1.4    t1: 2 + 0 - 1 = 1.0
    #                t2: 3 + .9*2.0 - 1.5 = 3.3  t3: 4 + .9*2.5 - 2 = 4.25
    #        adv     t3 = 4.25, t2 = 3.3 + .45*4.25 = 5.2125, t1 = 1.0 (end),
    #                t0 = 1.4 + .45*1.0 = 1.85
    # env 1: deltas  t0: 0 + .9 - 1 = -0.1   t1: 1 + .9 - 1 = 0.9
    #                t2: 0 + .9*3.0 - 1 = 1.7 (truncation bootstrap)   t3: 1 + 0 - 1 = 0.0
    #        adv     t3 = 0.0, t2 = 1.7 (end), t1 = 0.9 + .45*1.7 = 1.665,
    #                t0 = -0.1 + .45*1.665 = 0.64925
    adv, ret = compute_gae(**_example(), gamma=GAMMA, lam=LAM)
    expected_adv = np.column_stack([[1.85, 1.0, 5.2125, 4.25], [0.64925, 1.665, 1.7, 0.0]])
    expected_ret = np.column_stack([[2.35, 2.0, 6.7125, 6.25], [1.64925, 2.665, 2.7, 1.0]])
    assert adv.dtype == np.float32 and ret.dtype == np.float32
    np.testing.assert_allclose(adv, expected_adv, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(ret, expected_ret, rtol=1e-6, atol=1e-6)


def _random_case(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    shape = (12, 3)
    terminated = rng.random(shape) < 0.15
    ends = terminated | (rng.random(shape) < 0.15)
    ends[-1] = True
    values = rng.normal(size=shape)
    # Within an episode the next state's value is the next step's; at an end, a bootstrap.
    next_values = np.where(ends, rng.normal(size=shape), np.roll(values, -1, axis=0))
    return {
        "rewards": rng.normal(size=shape),
        "values": values,
        "next_values": next_values,
        "terminated": terminated,
        "episode_end": ends,
    }


def _naive_return_minus_value(case: dict[str, np.ndarray], gamma: float) -> np.ndarray:
    """Discounted reward-to-go to the episode end, plus the bootstrap, minus V."""
    r, v, nv = case["rewards"], case["values"], case["next_values"]
    t_len, n_env = r.shape
    out = np.zeros_like(r)
    for e in range(n_env):
        for t in range(t_len):
            total, k = 0.0, t
            while True:
                total += gamma ** (k - t) * r[k, e]
                if case["episode_end"][k, e]:
                    break
                k += 1
            if not case["terminated"][k, e]:
                total += gamma ** (k - t + 1) * nv[k, e]
            out[t, e] = total - v[t, e]
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lambda_one_is_discounted_return_minus_value(seed: int) -> None:
    case = _random_case(seed)
    adv, ret = compute_gae(**case, gamma=0.97, lam=1.0)
    np.testing.assert_allclose(adv, _naive_return_minus_value(case, 0.97), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret, adv + case["values"], rtol=1e-5, atol=1e-5)


def test_lambda_zero_is_td_error() -> None:
    case = _random_case(3)
    adv, _ = compute_gae(**case, gamma=0.97, lam=0.0)
    next_v = np.where(case["terminated"], 0.0, case["next_values"])
    td = case["rewards"] + 0.97 * next_v - case["values"]
    np.testing.assert_allclose(adv, td, rtol=1e-5, atol=1e-6)


def test_terminated_step_cuts_the_recursion_even_if_not_marked_as_end() -> None:
    case = _example()
    case["episode_end"] = np.zeros_like(case["terminated"])
    case["episode_end"][-1] = True
    case["episode_end"][2, 1] = True  # env 1's truncation stays an end
    adv, _ = compute_gae(**case, gamma=GAMMA, lam=LAM)
    np.testing.assert_allclose(adv[:2, 0], [1.85, 1.0], rtol=1e-6)


def test_one_dimensional_input_is_one_env() -> None:
    case = {k: v[:, 0] for k, v in _example().items()}
    adv, _ = compute_gae(**case, gamma=GAMMA, lam=LAM)
    np.testing.assert_allclose(adv, [1.85, 1.0, 5.2125, 4.25], rtol=1e-6)


def test_shape_mismatch_is_rejected() -> None:
    case = _example()
    case["values"] = case["values"][:3]
    with pytest.raises(ValueError, match="values"):
        compute_gae(**case, gamma=GAMMA, lam=LAM)


def test_discounted_sum_resets_at_episode_end() -> None:
    x = np.array([1.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(discounted_sum(x, 0.5), [1.875, 1.75, 1.5, 1.0])
    ends = np.array([False, True, False, False])
    np.testing.assert_allclose(discounted_sum(x, 0.5, ends), [1.5, 1.0, 1.5, 1.0])
