"""The per-process stepping loop of the rollout engine.

An `EnvSlice` owns env slots (one `MjData` each, with its generator and
episode counters), keyed by a global env id. Training collections reuse the
same slots every time, so episodes run on across collections as in SB3 and
CleanRL and the agent sees whole episodes of length up to H; a `fresh_start`
training collection (rllab's whole episodes, `trpo_preset="rllab"`) resets
every slot first instead, drawing the reset noise from the slot's own
generator; evaluation collections use fresh slots that start with a reset and
are dropped after.

The steps' random numbers are drawn from each env's generator a window of
`NOISE_WINDOW` steps at a time: a collection no longer than that draws all
of them up front, and a longer one draws the next window when it gets there.

A `DRAW_MEMBER` env (RAP's population) draws its herd member uniformly at
every episode start from a second generator of its own (seeded by the run
seed and env id, spawn key 1), so the draws leave the noise streams as they
are; the member in play is part of the slot's state (and of checkpoints).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from worker.rl.envs import ENV_SPECS, NOMINAL, Physics, Task, body_ids, build_model, reset_data
from worker.rl.trajectories import (
    DRAW_MEMBER,
    NO_ADVERSARY,
    RANDOM_ADVERSARY,
    CollectRequest,
    HerdWeights,
    RawPolicy,
    Rollout,
)

_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
_MEMBER_STREAM = 1
"""Spawn key of an env's member-draw generator (its noise generator has none)."""
NOISE_WINDOW = 100_000
"""Steps of noise per env drawn at a time (bounds its memory, whatever the collection's length)."""


class _Torchified:
    """HerdWeights as torch tensors (zero-copy views of the arrays)."""

    def __init__(self, w: HerdWeights) -> None:
        self.agent = [(torch.from_numpy(W), torch.from_numpy(b)) for W, b in w.agent]
        self.herd = [(torch.from_numpy(W), torch.from_numpy(b)) for W, b in w.herd]
        self.agent_std = np.exp(w.agent_log_std.astype(np.float64)).astype(np.float32)
        self.herd_std = np.exp(w.herd_log_std.astype(np.float64)).astype(np.float32)
        self.mean, self.inv_std, self.clip = w.obs_mean, w.obs_inv_std, w.obs_clip
        self.agent_fn = w.agent_fn


ROW_BLOCK = 4
"""Every policy product here has a multiple of this many rows (padded with zero rows,
then cut): MKL's sgemm computes a product's rows in blocks of 4 and its 1 to 3 leftover
rows with other kernels (seen on an AVX-512 machine), so without the padding an env's
action would depend, in its last bits, on where it falls in its product (a grid cell
against the nominal run, one adversary scored alone against its herd). Padded, addmm and
baddbmm give each row the same bits whatever rows share its product
(tests/unit/test_stepping.py)."""


def padded_rows(x: torch.Tensor, dim: int = 0) -> torch.Tensor:
    """`x` with zero rows appended along `dim` up to a multiple of ROW_BLOCK."""
    n = x.shape[dim]
    extra = -n % ROW_BLOCK
    if not extra:
        return x
    shape = list(x.shape)
    shape[dim] = extra
    return torch.cat([x, x.new_zeros(shape)], dim)


def _agent_mean(layers: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor) -> torch.Tensor:
    n, x = len(x), padded_rows(x)
    for W, b in layers[:-1]:
        x = torch.tanh(torch.addmm(b, x, W))
    W, b = layers[-1]
    return torch.addmm(b, x, W)[:n]


def _outside_mean(policy: RawPolicy, obs: np.ndarray) -> np.ndarray:
    """An outside agent's mean actions, its batch padded as ours (ROW_BLOCK)."""
    padded = padded_rows(torch.from_numpy(obs)).numpy()
    return np.asarray(policy.act_raw(padded))[: len(obs)]


def _layers_mean(
    layers: list[tuple[torch.Tensor, torch.Tensor]], h: torch.Tensor, batched: bool
) -> torch.Tensor:
    """A tanh MLP on (rows, in), or on (groups, rows, in) with stacked weights."""
    rows = h.shape[1] if batched else h.shape[0]
    h = padded_rows(h, 1 if batched else 0)
    mm = torch.baddbmm if batched else torch.addmm
    for W, b in layers[:-1]:
        h = torch.tanh(mm(b, h, W))
    W, b = layers[-1]
    out = mm(b, h, W)
    return out[:, :rows] if batched else out[:rows]


class _HerdForward:
    """The herd's mean actions for a slice's envs: one stacked forward per layer.

    Envs are grouped by adversary. When the herd's envs are contiguous groups
    of one size c, the slice runs one baddbmm per layer on (groups, c, in);
    otherwise it loops over groups. DRAW_MEMBER envs change member between
    episodes, so they are regrouped every step: each env's row goes to its
    member's place in an (m, c, in) stack, c the most envs any member has that
    step (the other places zero), and one baddbmm per layer runs all m.
    """

    def __init__(self, weights: _Torchified, adversary: np.ndarray) -> None:
        self.n_envs = len(adversary)
        self.draw = np.flatnonzero(adversary == DRAW_MEMBER)
        self.draw_rows = torch.from_numpy(self.draw)  # made once, indexed every step
        self.all_layers = weights.herd
        self.m = len(weights.herd_std)
        herd_envs = np.flatnonzero(adversary >= 0)
        members = adversary[herd_envs]
        self.groups = list(dict.fromkeys(members.tolist()))
        self.index = [herd_envs[members == g] for g in self.groups]
        c = len(self.index[0]) if self.groups else 0
        self.stacked = bool(self.groups) and all(
            np.array_equal(ix, self.index[0][0] + np.arange(i * c, (i + 1) * c))
            for i, ix in enumerate(self.index)
        )
        sel = torch.as_tensor(self.groups, dtype=torch.long)
        self.layers = [(W[sel], b[sel]) for W, b in weights.herd] if self.groups else []

    def __call__(self, x: torch.Tensor, member: np.ndarray) -> np.ndarray | None:
        """Mean actions (E, out); `member` is each env's member this step (read at draw envs)."""
        if not self.groups and not len(self.draw):
            return None
        out_dim = self.all_layers[-1][0].shape[-1]
        full = np.zeros((self.n_envs, out_dim), np.float32)
        if len(self.draw):
            full[self.draw] = self._drawn(x[self.draw_rows], member[self.draw])
        if not self.groups:
            return full
        if self.stacked:
            lo, c, g = int(self.index[0][0]), len(self.index[0]), len(self.groups)
            h = x[lo : lo + c * g].reshape(g, c, -1)
            out = _layers_mean(self.layers, h, batched=True)
            full[lo : lo + c * g] = out.reshape(c * g, -1).numpy()
            return full
        for g, ix in enumerate(self.index):
            group = [(W[g], b[g, 0]) for W, b in self.layers]
            full[ix] = _layers_mean(group, x[torch.from_numpy(ix)], batched=False).numpy()
        return full

    def _drawn(self, x: torch.Tensor, members: np.ndarray) -> np.ndarray:
        """Each row's member's mean action: rows placed by member in one (m, c, in) stack."""
        counts = np.bincount(members, minlength=self.m)
        order = np.argsort(members, kind="stable")
        place = np.empty(len(members), np.int64)
        place[order] = np.arange(len(members)) - (np.cumsum(counts) - counts)[members[order]]
        who, where = torch.from_numpy(members.astype(np.int64)), torch.from_numpy(place)
        h = x.new_zeros((self.m, int(counts.max()), x.shape[1]))
        h[who, where] = x
        return _layers_mean(self.all_layers, h, batched=True)[who, where].numpy()


@dataclass
class _Slot:
    """One env: its physics, generator and the episode in progress."""

    model: mujoco.MjModel
    data: mujoco.MjData
    rng: np.random.Generator
    ep_return: float = 0.0
    ep_len: int = 0
    member: int = -1
    """The herd member of the episode in progress, for DRAW_MEMBER requests (-1: none drawn)."""
    member_rng: np.random.Generator | None = None
    """Draws `member` at episode starts; made at the slot's first DRAW_MEMBER collection."""


class EnvSlice:
    """Steps a set of env slots with raw MjData; one per rollout process."""

    def __init__(self, env_id: str, bodies: tuple[str, ...], force_bound: float) -> None:
        self.spec = ENV_SPECS[env_id]
        self.bodies = self.spec.resolve_bodies(bodies)
        self.force_bound = force_bound
        self.task = Task(self.spec)
        self.models: dict[Physics, mujoco.MjModel] = {}
        self.slots: dict[int, _Slot] = {}
        self.body_ids = body_ids(build_model(env_id), self.bodies)

    def _model(self, physics: Physics) -> mujoco.MjModel:
        if physics not in self.models:
            self.models[physics] = build_model(self.spec.env_id, physics)
        return self.models[physics]

    def _new_slot(self, seed: int, env_id: int, physics: Physics) -> _Slot:
        model = self._model(physics)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, env_id])))
        slot = _Slot(model, mujoco.MjData(model), rng)
        self.reset(slot)
        return slot

    def reset(self, slot: _Slot) -> None:
        qpos, qvel = self.task.reset_state(slot.rng)
        reset_data(slot.model, slot.data, qpos, qvel)
        slot.ep_return, slot.ep_len = 0.0, 0

    def _slots(self, req: CollectRequest) -> list[_Slot]:
        ids = req.ids()
        physics = req.physics or [NOMINAL] * len(ids)
        if not req.persistent:
            return [self._new_slot(req.seed, int(i), p) for i, p in zip(ids, physics, strict=True)]
        for i, p in zip(ids, physics, strict=True):
            if int(i) not in self.slots:
                self.slots[int(i)] = self._new_slot(req.seed, int(i), p)
            elif req.fresh_start:
                self.reset(self.slots[int(i)])
        slots = [self.slots[int(i)] for i in ids]
        if req.fresh_start:
            for slot in slots:
                slot.member = -1  # a new episode: a DRAW_MEMBER env draws its member anew
        return slots

    def run(self, req: CollectRequest, weights: HerdWeights) -> Rollout:
        return _SliceRun(self, req, _Torchified(weights), self._slots(req)).loop()

    def state_dict(self) -> dict[int, str]:
        """Every persistent slot's full integration state, generators, episode counters and
        drawn member."""
        out = {}
        for env_id, s in self.slots.items():
            size = mujoco.mj_stateSize(s.model, _STATE_SPEC)
            state = np.empty(size)
            mujoco.mj_getState(s.model, s.data, state, _STATE_SPEC)
            out[env_id] = json.dumps(
                {
                    "state": state.tolist(),
                    "rng": s.rng.bit_generator.state,
                    "ep_return": s.ep_return,
                    "ep_len": s.ep_len,
                    "member": s.member,
                    "member_rng": None
                    if s.member_rng is None
                    else s.member_rng.bit_generator.state,
                }
            )
        return out

    def load_state_dict(self, states: dict[int, str]) -> None:
        for env_id, text in states.items():
            d = json.loads(text)
            model = self._model(NOMINAL)
            rng = np.random.Generator(np.random.PCG64())
            rng.bit_generator.state = d["rng"]
            slot = _Slot(model, mujoco.MjData(model), rng, d["ep_return"], d["ep_len"])
            slot.member = int(d.get("member", -1))  # absent before RAP's per-episode draws
            if d.get("member_rng") is not None:
                slot.member_rng = np.random.Generator(np.random.PCG64())
                slot.member_rng.bit_generator.state = d["member_rng"]
            mujoco.mj_setState(model, slot.data, np.array(d["state"]), _STATE_SPEC)
            mujoco.mj_forward(model, slot.data)
            self.slots[int(env_id)] = slot


class _SliceRun:
    """One collection on one slice: the per-step loop and its bookkeeping."""

    def __init__(self, owner: EnvSlice, req: CollectRequest, w: _Torchified, slots: list) -> None:
        self.o, self.req, self.w, self.slots = owner, req, w, slots
        n = self.n = len(slots)
        task = owner.task
        self.ctrl = [s.data.ctrl for s in slots]
        self.xfrc = [s.data.xfrc_applied for s in slots]
        self.qpos_views = [s.data.qpos for s in slots]
        self.qvel_views = [s.data.qvel for s in slots]
        self.qpos = np.array(self.qpos_views, dtype=np.float64).reshape(n, task.nq)
        self.qvel = np.array(self.qvel_views, dtype=np.float64).reshape(n, task.nv)
        self.herd = _HerdForward(w, req.adversary)
        self.member = self._members()
        self.pushed = req.adversary != NO_ADVERSARY
        self.adv_dim = 2 * len(owner.bodies)
        self.T = req.n_steps if req.n_steps > 0 else req.horizon * req.n_episodes
        self.ep_return = np.array([s.ep_return for s in slots])
        self.ep_len = np.array([s.ep_len for s in slots], dtype=np.int64)
        self.episodes_left = np.full(n, max(req.n_episodes, 1))
        self.returns: list[list[float]] = [[] for _ in range(n)]
        self.lengths: list[list[int]] = [[] for _ in range(n)]
        self._draw_noise(0)

    def _members(self) -> np.ndarray:
        """Each env's member now: its adversary code, or for a DRAW_MEMBER env the member of
        its episode in progress (drawn now if it has none)."""
        member = np.array(self.req.adversary, np.int64)
        draw = np.flatnonzero(member == DRAW_MEMBER)
        m = len(self.w.herd_std)
        if len(draw) and m == 0:
            raise ValueError("DRAW_MEMBER needs a herd")
        ids = self.req.ids()
        for i in draw:
            slot = self.slots[i]
            if slot.member_rng is None:
                seq = np.random.SeedSequence(
                    [self.req.seed, int(ids[i])], spawn_key=(_MEMBER_STREAM,)
                )
                slot.member_rng = np.random.Generator(np.random.PCG64(seq))
            if not 0 <= slot.member < m:
                slot.member = int(slot.member_rng.integers(m))
            member[i] = slot.member
        return member

    def _redraw(self, i: int) -> None:
        """A new episode starts on env i: a DRAW_MEMBER env draws its member anew."""
        if self.req.adversary[i] == DRAW_MEMBER:
            slot = self.slots[i]
            assert slot.member_rng is not None
            slot.member = int(slot.member_rng.integers(len(self.w.herd_std)))
            self.member[i] = slot.member

    def _draw_noise(self, start: int) -> None:
        """The random numbers of steps start .. start + NOISE_WINDOW - 1 (at most to the end),
        drawn from each env's generator: per env, agent noise, then adversary noise, then action
        noise, each for the whole window."""
        req, T, act_dim = self.req, min(self.T - start, NOISE_WINDOW), self.o.task.nu
        self.noise_start = start
        self.agent_noise = np.zeros((T, self.n, act_dim), np.float32)
        self.adv_noise = np.zeros((T, self.n, self.adv_dim), np.float32)
        self.extra_noise = np.zeros((T, self.n, act_dim))
        for i, slot in enumerate(self.slots):
            if not req.deterministic:
                self.agent_noise[:, i] = slot.rng.standard_normal((T, act_dim), dtype=np.float32)
            a = req.adversary[i]
            if a == RANDOM_ADVERSARY:
                self.adv_noise[:, i] = slot.rng.uniform(-1.0, 1.0, (T, self.adv_dim))
            elif a == DRAW_MEMBER and not req.adversary_deterministic:
                # unit normals: scaled each step by the std of the member in play
                self.adv_noise[:, i] = slot.rng.standard_normal((T, self.adv_dim), np.float32)
            elif a >= 0 and not req.adversary_deterministic:
                std = self.w.herd_std[a]
                self.adv_noise[:, i] = std * slot.rng.standard_normal((T, self.adv_dim), np.float32)
            if req.action_noise > 0:
                self.extra_noise[:, i] = req.action_noise * slot.rng.standard_normal((T, act_dim))

    def _actions(self, t: int, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(raw agent sample, env control, raw adversary sample) for step t."""
        w = self.w
        if t >= self.noise_start + len(self.agent_noise):
            self._draw_noise(t)
        k = t - self.noise_start
        x = torch.from_numpy(np.clip((obs - w.mean) * w.inv_std, -w.clip, w.clip))
        with torch.inference_mode():
            mean = (
                _agent_mean(w.agent, x).numpy()
                if w.agent_fn is None
                else _outside_mean(w.agent_fn, obs)
            )
            herd_mean = self.herd(x, self.member)
        sample = mean + w.agent_std * self.agent_noise[k]
        ctrl = np.clip(sample, -1.0, 1.0).astype(np.float64)
        if self.req.action_noise > 0:
            ctrl = np.clip(ctrl + self.extra_noise[k], -1.0, 1.0)
        if not self.pushed.any():
            return sample, ctrl, None
        noise = self.adv_noise[k]
        draw = self.herd.draw
        if len(draw) and not self.req.adversary_deterministic:
            noise = noise.copy()
            noise[draw] = self.w.herd_std[self.member[draw]] * noise[draw]
        adv = noise if herd_mean is None else herd_mean + noise
        return sample, ctrl, adv

    def _physics(self, active: np.ndarray, ctrl: np.ndarray, adv: np.ndarray | None) -> None:
        ids, frame_skip = self.o.body_ids, self.o.spec.frame_skip
        force = None
        if adv is not None:
            force = np.clip(adv, -1.0, 1.0).astype(np.float64) * self.o.force_bound
            force[~self.pushed] = 0.0
        for i in active:
            self.ctrl[i][:] = ctrl[i]
            if force is not None:
                xf = self.xfrc[i]
                xf[ids, 0] = force[i, 0::2]
                xf[ids, 2] = force[i, 1::2]
            slot = self.slots[i]
            mujoco.mj_step(slot.model, slot.data, nstep=frame_skip)
            self.qpos[i] = self.qpos_views[i]
            self.qvel[i] = self.qvel_views[i]

    def loop(self) -> Rollout:
        req, task = self.req, self.o.task
        training = req.n_steps > 0
        rec = _Recorder(self.T, self.n, task.obs_dim, task.nu, self.adv_dim) if req.record else None
        active = np.arange(self.n)
        obs = task.observe(self.qpos, self.qvel).astype(np.float32)
        steps = 0
        for t in range(self.T):
            sample, ctrl, adv = self._actions(t, obs)
            x_before = self.qpos[:, 0].copy()
            self._physics(active, ctrl, adv)
            reward, terminated = task.reward(x_before, self.qpos, self.qvel, ctrl)
            self.ep_return[active] += reward[active]
            self.ep_len[active] += 1
            next_obs = task.observe(self.qpos, self.qvel).astype(np.float32)
            truncated = (self.ep_len >= req.horizon) & ~terminated
            if rec is not None:
                rec.add(t, obs, sample, adv, reward, terminated, truncated, next_obs, self.member)
            ended = np.flatnonzero(terminated | truncated)
            obs = self._end_episodes(ended if training else np.intersect1d(ended, active), next_obs)
            steps = t + 1
            if not training:
                active = np.flatnonzero(self.episodes_left > 0)
                if len(active) == 0:
                    break
        return self._result(rec, steps)

    def _end_episodes(self, ended: np.ndarray, obs: np.ndarray) -> np.ndarray:
        for i in ended:
            self.returns[i].append(float(self.ep_return[i]))
            self.lengths[i].append(int(self.ep_len[i]))
            self.episodes_left[i] -= 1
            if self.req.n_steps > 0 or self.episodes_left[i] > 0:
                slot = self.slots[i]
                self.o.reset(slot)
                self.qpos[i] = self.qpos_views[i]
                self.qvel[i] = self.qvel_views[i]
                obs[i] = self.o.task.observe(self.qpos[i : i + 1], self.qvel[i : i + 1])[0]
                self._redraw(i)
            self.ep_return[i], self.ep_len[i] = 0.0, 0
        return obs

    def _result(self, rec: _Recorder | None, steps: int) -> Rollout:
        for i, slot in enumerate(self.slots):
            slot.ep_return, slot.ep_len = float(self.ep_return[i]), int(self.ep_len[i])
            self.xfrc[i][:] = 0.0
        out = Rollout(
            adversary=np.asarray(self.req.adversary),
            episode_returns=self.returns,
            episode_lengths=self.lengths,
            partial_returns=self.ep_return.copy(),
            partial_lengths=self.ep_len.copy(),
            norm=(self.w.mean, self.w.inv_std, self.w.clip),
        )
        if rec is not None:
            rec.fill(out, steps)
        return out


class _Recorder:
    """Preallocated (T, E, ...) trajectory arrays."""

    def __init__(self, T: int, n: int, obs_dim: int, act_dim: int, adv_dim: int) -> None:
        self.obs = np.zeros((T, n, obs_dim), np.float32)
        self.actions = np.zeros((T, n, act_dim), np.float32)
        self.adv = np.zeros((T, n, adv_dim), np.float32)
        self.rewards = np.zeros((T, n))
        self.terminated = np.zeros((T, n), bool)
        self.truncated = np.zeros((T, n), bool)
        self.final_obs = np.zeros((T, n, obs_dim), np.float32)
        self.members = np.zeros((T, n), np.int64)
        self.has_adv = False

    def add(self, t, obs, sample, adv, reward, terminated, truncated, next_obs, member) -> None:
        self.obs[t] = obs
        self.members[t] = member
        self.actions[t] = sample
        if adv is not None:
            self.adv[t] = adv
            self.has_adv = True
        self.rewards[t] = reward
        self.terminated[t] = terminated
        self.truncated[t] = truncated
        keep = truncated if t < len(self.obs) - 1 else ~terminated
        self.final_obs[t, keep] = next_obs[keep]

    def fill(self, out: Rollout, steps: int) -> None:
        out.obs = self.obs[:steps]
        out.agent_actions = self.actions[:steps]
        out.adversary_actions = self.adv[:steps] if self.has_adv else None
        out.rewards = self.rewards[:steps]
        out.terminated = self.terminated[:steps]
        out.truncated = self.truncated[:steps]
        out.final_obs = self.final_obs[:steps]
        out.members = self.members[:steps]
