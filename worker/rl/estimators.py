"""R-hat: the herd's return estimates from windows of persistent collections.

Training collections are persistent (an env's episode runs on across
collections), so a window of N steps per env rarely holds whole episodes:
episodes start before it and end after it. The estimand is the expected
undiscounted return of a whole episode, capped at H:

    R(theta, phi) = E[sum of rewards over one episode of at most H steps].

By the renewal-reward theorem R = r * E[L]: the long-run reward per step
times the expected episode length. The window estimates r directly (its mean
reward per step). E[L] comes from the termination hazard by episode age, as a
Kaplan-Meier estimate with delayed entry: every step of the window knows its
age (steps since its episode began, reconstructed from the episode counters),
so a step at age a that terminates is an event at a, and every other step is
at risk at a. Reaching H is censoring, not an event, so an agent that never
falls gets E[L] = H whatever the phase of the window. The hazard is piecewise
constant over age bins (H / 40 steps wide), which keeps it stable with few
steps per age.

Short windows see few events, and ages a window does not cover carry no
information of their own. So each member's hazard is shrunk toward a prior
built from the whole herd's windows (current and, exponentially decayed,
past collections): with n steps and d events of its own in a bin, the
member's hazard there is (d + kappa * h_prior) / (n + kappa), kappa one bin
width of pseudo-steps. Where a member has data, its own rate dominates;
where it has none, the herd's hazard fills in. docs/rl-core.md has the
measured bias and spread (benchmarks/bench_estimator.py) and the old
estimator's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from worker.rl.trajectories import Rollout

N_BINS = 40
"""Age bins of the hazard: H / N_BINS steps each (at least 1)."""
PRIOR_DECAY = 0.8
"""Weight of the herd prior's past collections, per collection."""


def bin_width(horizon: int) -> int:
    return max(1, -(-horizon // N_BINS))


def n_bins(horizon: int) -> int:
    """How many age bins of `bin_width` cover ages 0 .. horizon - 1."""
    return -(-horizon // bin_width(horizon))


def step_ages(rollout: Rollout, envs: np.ndarray | None = None) -> np.ndarray:
    """(T, E') age of each step: steps its episode had taken before it (0: first step).

    Reconstructed from the counters the rollout carries: an env whose window
    holds an episode end knows that episode's length (`episode_lengths`), one
    without knows its age at the end (`partial_lengths`).
    """
    assert rollout.terminated is not None and rollout.truncated is not None
    cols = np.arange(rollout.terminated.shape[1]) if envs is None else np.asarray(envs)
    ends = rollout.terminated[:, cols] | rollout.truncated[:, cols]
    T = ends.shape[0]
    ages = np.empty(ends.shape, np.int64)
    for j, e in enumerate(cols):
        end_steps = np.flatnonzero(ends[:, j])
        if len(end_steps):
            start_age = rollout.episode_lengths[int(e)][0] - int(end_steps[0]) - 1
        else:
            start_age = int(rollout.partial_lengths[int(e)]) - T
        starts = np.concatenate([[0], end_steps + 1])
        offsets = np.zeros(T, np.int64)
        offsets[starts[starts < T]] = 1
        segment = np.cumsum(offsets) - 1  # which episode of the window each step is in
        first_step = starts[segment]
        ages[:, j] = np.arange(T) - first_step + np.where(segment == 0, start_age, 0)
    return ages


def hazard_counts(
    ages: np.ndarray, terminated: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Steps at risk and terminations per age bin."""
    width, bins = bin_width(horizon), n_bins(horizon)
    b = np.minimum(ages // width, bins - 1).ravel()
    at_risk = np.bincount(b, minlength=bins).astype(np.float64)
    events = np.bincount(b[terminated.ravel()], minlength=bins).astype(np.float64)
    return at_risk, events


def expected_length(hazard: np.ndarray, horizon: int) -> float:
    """E[min(L, H)] for a per-step hazard constant within each age bin.

    A bin of s steps at hazard h adds alive * (1 - (1 - h)^s) / h, computed as
    -expm1(s * log1p(-h)) / h: the plain form cancels to 0 (or worse) once h is below
    about 1e-13, and a long train's decayed prior leaves hazards of 1e-20 and less in
    the bins where falls stopped long ago, which then counted as no steps at all.
    """
    width = bin_width(horizon)
    total, alive = 0.0, 1.0
    for b, h in enumerate(hazard):
        steps = min(width, horizon - b * width)
        if h <= 0.0:
            total += alive * steps
            continue
        expected, stay = bin_survival(min(float(h), 1.0), steps)
        total += alive * expected
        alive *= stay
        if alive == 0.0:
            break
    return total


def bin_survival(h: float, steps: int) -> tuple[float, float]:
    """One bin of `steps` steps at hazard 0 < h <= 1: the expected steps survived in it,
    (1 - (1 - h)^steps) / h, and the chance to outlive it, (1 - h)^steps."""
    log_stay = steps * np.log1p(-h) if h < 1.0 else -np.inf
    return float(-np.expm1(log_stay)) / h, float(np.exp(log_stay))


@dataclass
class HazardPrior:
    """The herd's pooled, exponentially decayed hazard: the shrinkage target of each member."""

    horizon: int
    decay: float = PRIOR_DECAY
    at_risk: np.ndarray = field(init=False)
    events: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        bins = n_bins(self.horizon)
        self.at_risk = np.zeros(bins)
        self.events = np.zeros(bins)

    def observe(self, ages: np.ndarray, terminated: np.ndarray) -> None:
        """One collection's steps: older collections' weight falls by `decay`."""
        n, d = hazard_counts(ages, terminated, self.horizon)
        self.at_risk = self.decay * self.at_risk + n
        self.events = self.decay * self.events + d

    def hazard(self) -> np.ndarray:
        total = self.at_risk.sum()
        pooled = self.events.sum() / total if total > 0 else 0.0
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = self.events / self.at_risk
        return np.where(self.at_risk > 0, rate, pooled)

    def state_dict(self) -> dict[str, Any]:
        return {"at_risk": self.at_risk.tolist(), "events": self.events.tolist()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.at_risk = np.asarray(state["at_risk"], np.float64)
        self.events = np.asarray(state["events"], np.float64)


def estimate_return(
    rollout: Rollout,
    envs: np.ndarray,
    horizon: int,
    prior: HazardPrior | None = None,
    ages: np.ndarray | None = None,
    discount: float = 1.0,
    reward_prior: AgeRewardPrior | None = None,
) -> float:
    """R-hat of the policies behind `envs`: reward per step x Kaplan-Meier E[L].

    `prior` (the herd's hazard) fills the age bins the window barely covers;
    None: the window's own pooled hazard does. `ages` may be passed when
    already computed (`step_ages(rollout, envs)`). `discount` below 1: the
    discounted return instead (`discounted_estimate`, the reward's age profile
    from `reward_prior`, None: these envs' own window); the trainer ranks by 1.
    """
    assert rollout.rewards is not None and rollout.terminated is not None
    envs = np.asarray(envs)
    ages = step_ages(rollout, envs) if ages is None else ages
    rewards, terminated = rollout.rewards[:, envs], rollout.terminated[:, envs]
    if discount < 1.0:
        hazard = _member_hazard(ages, terminated, horizon, prior)
        profile = reward_prior or AgeRewardPrior(horizon, decay=0.0).observed(ages, rewards)
        return discounted_estimate(rewards, ages, hazard, profile, discount)
    return _masked_estimate(rewards, ages, terminated, horizon, prior)


def jackknife_error(
    rollout: Rollout,
    envs: np.ndarray,
    horizon: int,
    prior: HazardPrior | None = None,
    ages: np.ndarray | None = None,
) -> float | None:
    """Standard error of `estimate_return` by leave-one-env-out jackknife (None: one env).

    The envs of one member are independent given the policies, so the spread of
    the estimate without each of them measures the sampling noise of the
    episodes the estimate contains.
    """
    envs = np.asarray(envs)
    if len(envs) < 2:
        return None
    ages = step_ages(rollout, envs) if ages is None else ages
    keep = ~np.eye(len(envs), dtype=bool)
    return _jackknife([estimate_return(rollout, envs[k], horizon, prior, ages[:, k]) for k in keep])


def _jackknife(leave_one_out: list[float]) -> float:
    """The jackknife standard error from the leave-one-out estimates."""
    v, n = np.asarray(leave_one_out), len(leave_one_out)
    return float(np.sqrt((n - 1) / n * ((v - v.mean()) ** 2).sum()))


def renewal_ratio(rollout: Rollout, envs: np.ndarray, horizon: int) -> float:
    """The estimator before this module (kept for benchmarks/bench_estimator.py only).

    Window reward / episode ends, counting the cut at H as an end; reward rate
    x H when none ended. Biased when windows are shorter than H: its value
    depends on how many cuts at H fall in the window.
    """
    assert rollout.rewards is not None and rollout.terminated is not None
    assert rollout.truncated is not None
    rewards = rollout.rewards[:, envs]
    ends = int((rollout.terminated[:, envs] | rollout.truncated[:, envs]).sum())
    if ends == 0:
        return float(rewards.mean() * horizon)
    return float(rewards.sum() / ends)


def member_return(
    rollout: Rollout,
    member: int,
    horizon: int,
    prior: HazardPrior | None = None,
    ages: np.ndarray | None = None,
) -> float | None:
    """R-hat of one herd member from the steps it acted on (`rollout.members == member`).

    For RAP's shared batch, where each env draws its member per episode: the
    member's steps are whole segments of its own episodes, each at its true
    age, so reward per step x Kaplan-Meier E[L] over them is the same
    renewal-reward estimate as `estimate_return` over a member's fixed envs.
    None when the member acted on no step. `ages`: `step_ages(rollout)`, all
    columns, when already computed.
    """
    mask, ages = _member_steps(rollout, member, ages)
    return _steps_estimate(rollout, mask, ages, horizon, prior) if mask.any() else None


def member_jackknife_error(
    rollout: Rollout,
    member: int,
    horizon: int,
    prior: HazardPrior | None = None,
    ages: np.ndarray | None = None,
) -> float | None:
    """Leave-one-env-out jackknife error of `member_return`, over the envs that drew the
    member (None: fewer than two)."""
    mask, ages = _member_steps(rollout, member, ages)
    envs = np.flatnonzero(mask.any(axis=0))
    if len(envs) < 2:
        return None
    values = []
    for e in envs:
        keep = mask.copy()
        keep[:, e] = False
        values.append(_steps_estimate(rollout, keep, ages, horizon, prior))
    return _jackknife(values)


def _member_steps(
    rollout: Rollout, member: int, ages: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """(T, E) mask of the steps `member` acted on, and every step's age."""
    assert rollout.members is not None
    return rollout.members == member, step_ages(rollout) if ages is None else ages


def _steps_estimate(
    rollout: Rollout, mask: np.ndarray, ages: np.ndarray, horizon: int, prior: HazardPrior | None
) -> float:
    assert rollout.rewards is not None and rollout.terminated is not None
    return _masked_estimate(
        rollout.rewards[mask], ages[mask], rollout.terminated[mask], horizon, prior
    )


def _masked_estimate(
    rewards: np.ndarray,
    ages: np.ndarray,
    terminated: np.ndarray,
    horizon: int,
    prior: HazardPrior | None,
) -> float:
    hazard = _member_hazard(ages, terminated, horizon, prior)
    return float(rewards.mean() * expected_length(hazard, horizon))


def _member_hazard(
    ages: np.ndarray, terminated: np.ndarray, horizon: int, prior: HazardPrior | None
) -> np.ndarray:
    """The member's hazard per age bin, shrunk toward the prior's (None: its own pooled)."""
    at_risk, events = hazard_counts(ages, terminated, horizon)
    if prior is None:
        prior = HazardPrior(horizon, decay=0.0)
        prior.observe(ages, terminated)
    kappa = float(bin_width(horizon))
    return (events + kappa * prior.hazard()) / (at_risk + kappa)


@dataclass
class AgeRewardPrior:
    """The herd's mean reward per step by age bin, pooled and decayed as `HazardPrior`:
    the age profile of the reward that the discounted estimate shrinks each member to."""

    horizon: int
    decay: float = PRIOR_DECAY
    steps: np.ndarray = field(init=False)
    reward: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        bins = n_bins(self.horizon)
        self.steps, self.reward = np.zeros(bins), np.zeros(bins)

    def observe(self, ages: np.ndarray, rewards: np.ndarray) -> None:
        b = _age_bins(ages, self.horizon)
        bins = len(self.steps)
        self.steps = self.decay * self.steps + np.bincount(b, minlength=bins)
        self.reward = self.decay * self.reward + np.bincount(
            b, weights=rewards.ravel(), minlength=bins
        )

    def observed(self, ages: np.ndarray, rewards: np.ndarray) -> AgeRewardPrior:
        self.observe(ages, rewards)
        return self

    def rate(self) -> np.ndarray:
        """Mean reward per step in each bin; the pooled mean in bins with no steps."""
        total = self.steps.sum()
        pooled = self.reward.sum() / total if total > 0 else 0.0
        with np.errstate(invalid="ignore", divide="ignore"):
            rate = self.reward / self.steps
        return np.where(self.steps > 0, rate, pooled)


def _age_bins(ages: np.ndarray, horizon: int) -> np.ndarray:
    return np.minimum(ages.ravel() // bin_width(horizon), n_bins(horizon) - 1)


def discounted_estimate(
    rewards: np.ndarray,
    ages: np.ndarray,
    hazard: np.ndarray,
    profile: AgeRewardPrior,
    discount: float,
) -> float:
    """The discounted return E[sum_t gamma^t r_t] of a whole episode of at most H steps.

    Discounting weighs an episode's early steps more, so the reward rate is no longer one
    number: it is taken per age bin, the member's mean reward of its steps there shrunk
    (one bin width of pseudo-steps, as the hazard) toward the herd's age profile scaled
    to the member's level (its reward over what the profile gives its steps), and each
    bin counts sum over its ages a of gamma^a P(step a is taken) (`discounted_weights`).
    """
    horizon = profile.horizon
    b = _age_bins(ages, horizon)
    bins = len(hazard)
    n = np.bincount(b, minlength=bins).astype(np.float64)
    total = np.bincount(b, weights=rewards.ravel(), minlength=bins)
    herd = profile.rate()
    expected = float(n @ herd)
    level = total.sum() / expected if expected != 0.0 else 1.0
    kappa = float(bin_width(horizon))
    rate = (total + kappa * level * herd) / (n + kappa)
    return float(rate @ discounted_weights(hazard, horizon, discount))


def discounted_weights(hazard: np.ndarray, horizon: int, discount: float) -> np.ndarray:
    """Per age bin, sum over its ages a of discount^a P(the step at age a is taken), for a
    hazard constant within each bin: alive x discount^start x the geometric sum of
    q = discount (1 - h) over the bin's steps, (1 - q^s) / (1 - q), in expm1 form."""
    width = bin_width(horizon)
    out = np.zeros(len(hazard))
    alive, log_g = 1.0, float(np.log(discount))
    for b, h in enumerate(hazard):
        steps, start = min(width, horizon - b * width), b * width
        if steps <= 0 or alive == 0.0:
            break
        h = min(max(float(h), 0.0), 1.0)
        if h >= 1.0:
            out[b] = alive * np.exp(start * log_g)
            break
        log_q = log_g + float(np.log1p(-h))
        geometric = steps if log_q == 0.0 else float(np.expm1(steps * log_q) / np.expm1(log_q))
        out[b] = alive * np.exp(start * log_g) * geometric
        alive *= float(np.exp(steps * np.log1p(-h)))
    return out
