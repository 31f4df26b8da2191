"""Policies not trained here, through the evaluation suite: SB3 zips, ONNX files, TorchScript.

`load_policy(data, fmt, env_id)` turns a file's bytes into an `OutsidePolicy`,
which the rollout engine calls on raw observations (float32, (E, obs_dim)) for
the mean actions; the engine clips them to [-1, 1] (the three tasks' control
range) exactly as it clips a ROLAH agent's. docs/interop.md says what each
format may hold; in short:

- `sb3`: a Stable-Baselines3 `.zip` of an `ActorCriticPolicy` (PPO, A2C) with
  a Box observation and action space. It is read without SB3 and without
  unpickling anything: `data` is parsed as JSON (its cloudpickled entries are
  never decoded), `policy.pth` is loaded with `torch.load(weights_only=True)`,
  and the actor (the policy MLP and `action_net`) is rebuilt from the weights'
  shapes and `policy_kwargs.activation_fn`; its deterministic action is the
  Gaussian's mean, as SB3's `predict(deterministic=True)`.
- `onnx`: one float32 input (batch, obs_dim), the first output the action
  (batch, act_dim); run by onnxruntime on one thread. ONNX holds no code.
- `torchscript`: a `torch.jit` module whose forward maps observations to
  actions (a tuple's first item counts). Loading TorchScript runs code: CLI only.

Observation normalization (`ObsNorm`, SB3 VecNormalize's formula) is applied
before the model when given: for SB3 in a `rolah_obs_norm.json` member of the
zip or, in the CLI, a JSON file beside it (`obs_norm_from_vecnormalize` writes
one); ONNX and TorchScript carry theirs in the graph.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
import zipfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np

FORMATS = ("sb3", "onnx", "torchscript")
API_FORMATS = ("sb3", "onnx")
"""What loads without executing code: TorchScript runs its code when loaded."""
SUFFIXES = {".zip": "sb3", ".onnx": "onnx"}
MAX_POLICY_BYTES = 64 * 2**20
"""Largest file any loader reads; the API's uploads are also bounded by ROLAH_MAX_BODY_BYTES."""
MAX_ZIP_MEMBERS = 32
MAX_UNZIPPED_BYTES = 64 * 2**20
"""An SB3 zip may inflate to no more than this in all (a zip bomb is refused unread)."""
OBS_NORM_MEMBER = "rolah_obs_norm.json"
ENV_DIMS = {"Hopper-v5": (11, 3), "Walker2d-v5": (17, 6), "HalfCheetah-v5": (17, 6)}
"""(obs_dim, act_dim) per task, without loading MuJoCo (the API process checks uploads);
tests/unit/test_outside_policy.py holds them to worker.rl.envs.Task's."""
ACTIVATIONS = ("Tanh", "ReLU", "ELU", "LeakyReLU", "SiLU", "GELU")
"""SB3's `activation_fn`s (torch.nn classes, default arguments) the actor is rebuilt with."""
FORMAT_OPTIONS = {
    "sb3": "Stable-Baselines3 zip (PPO or A2C, MlpPolicy)",
    "onnx": "ONNX model",
    "torchscript": "TorchScript module",
}


class PolicyError(ValueError):
    """The file is not a policy we can load for this env; the message names the problem."""


@dataclass(frozen=True)
class ObsNorm:
    """SB3 VecNormalize's observation normalization: clip((obs - mean) / sqrt(var + eps), +-c)."""

    mean: np.ndarray
    var: np.ndarray
    epsilon: float = 1e-8
    clip: float = 10.0

    @classmethod
    def from_dict(cls, d: Any, obs_dim: int) -> ObsNorm:
        if not isinstance(d, dict) or set(d) - {"obs_mean", "obs_var", "epsilon", "clip_obs"}:
            raise PolicyError(
                "observation normalization: expected an object with obs_mean, obs_var and "
                "optionally epsilon, clip_obs"
            )
        try:
            mean = np.asarray(d["obs_mean"], dtype=np.float64)
            var = np.asarray(d["obs_var"], dtype=np.float64)
            eps, clip = float(d.get("epsilon", 1e-8)), float(d.get("clip_obs", 10.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise PolicyError(f"observation normalization: {exc}") from exc
        if mean.shape != (obs_dim,) or var.shape != (obs_dim,):
            raise PolicyError(
                f"observation normalization: obs_mean and obs_var must have {obs_dim} values, "
                f"got {mean.shape} and {var.shape}"
            )
        values = np.concatenate([mean, var, [eps]])
        if not np.isfinite(values).all() or (var < 0).any() or eps < 0 or not clip > 0:
            raise PolicyError(
                "observation normalization: values must be finite, var >= 0, clip > 0"
            )
        return cls(mean, var, eps, clip)

    def to_dict(self) -> dict[str, Any]:
        return {
            "obs_mean": self.mean.tolist(),
            "obs_var": self.var.tolist(),
            "epsilon": self.epsilon,
            "clip_obs": self.clip,
        }

    def apply(self, obs: np.ndarray) -> np.ndarray:
        x = (np.asarray(obs, np.float64) - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(x, -self.clip, self.clip).astype(np.float32)


def obs_norm_from_vecnormalize(venv: Any) -> dict[str, Any]:
    """The JSON of an SB3 `VecNormalize`'s observation statistics (for `rolah_obs_norm.json`)."""
    if not venv.norm_obs:
        raise ValueError("this VecNormalize does not normalize observations")
    return ObsNorm(
        np.asarray(venv.obs_rms.mean, np.float64),
        np.asarray(venv.obs_rms.var, np.float64),
        float(venv.epsilon),
        float(venv.clip_obs),
    ).to_dict()


def env_dims(env_id: str) -> tuple[int, int]:
    if env_id not in ENV_DIMS:
        raise PolicyError(f"env_id: unknown env {env_id!r}; one of {list(ENV_DIMS)}")
    return ENV_DIMS[env_id]


def format_of(path: str, fmt: str | None) -> str | None:
    """The policy format named, or inferred from the suffix (.zip, .onnx); None: a checkpoint."""
    if fmt is not None:
        return fmt
    for suffix, name in SUFFIXES.items():
        if path.lower().endswith(suffix):
            return name
    return None


# --- the actors ---------------------------------------------------------------------------


class _Actor:
    """Raw (normalized) observations -> mean actions, float32 (E, act_dim)."""

    def __call__(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class _TorchActor(_Actor):
    def __init__(self, module: Any) -> None:
        self.module = module

    def __call__(self, x: np.ndarray) -> np.ndarray:
        import torch

        with torch.inference_mode():
            out = self.module(torch.from_numpy(np.ascontiguousarray(x, np.float32)))
        if isinstance(out, tuple | list):
            out = out[0]
        return np.asarray(out.detach().numpy(), np.float32)


class _OnnxActor(_Actor):
    def __init__(self, data: bytes) -> None:
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        self.session = ort.InferenceSession(data, opts, providers=["CPUExecutionProvider"])
        self.input = self.session.get_inputs()[0].name

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out = self.session.run(None, {self.input: np.ascontiguousarray(x, np.float32)})
        return np.asarray(out[0], np.float32)


# --- SB3 zip, weights only ------------------------------------------------------------------


def _read_zip(data: bytes) -> dict[str, bytes]:
    try:
        z = zipfile.ZipFile(io.BytesIO(data))
        infos = z.infolist()
        if len(infos) > MAX_ZIP_MEMBERS:
            raise PolicyError(f"sb3: {len(infos)} zip members (at most {MAX_ZIP_MEMBERS})")
        if sum(i.file_size for i in infos) > MAX_UNZIPPED_BYTES:
            raise PolicyError(f"sb3: the zip inflates beyond {MAX_UNZIPPED_BYTES} bytes")
        wanted = {"data", "policy.pth", OBS_NORM_MEMBER}
        return {i.filename: z.read(i) for i in infos if i.filename in wanted}
    except (zipfile.BadZipFile, EOFError, ValueError, NotImplementedError) as exc:
        if isinstance(exc, PolicyError):
            raise
        raise PolicyError(f"sb3: not a readable zip file ({exc})") from exc


def _json(raw: bytes, what: str) -> Any:
    try:
        return json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as exc:
        raise PolicyError(f"sb3: {what} is not JSON ({exc})") from exc


def _box(space: Any, name: str) -> tuple[int, np.ndarray, np.ndarray]:
    """(dim, low, high) of a serialized gymnasium Box, read from its JSON fields only."""
    if not isinstance(space, dict) or "spaces.box.Box" not in str(space.get(":type:")):
        raise PolicyError(f"sb3: {name} must be a gymnasium Box, got {space!r:.80}")
    try:
        shape = json.loads(str(space["_shape"]))
        bounds = [
            np.array(str(space[k]).strip("[]").split(), dtype=np.float64) for k in ("low", "high")
        ]
    except (KeyError, ValueError) as exc:
        raise PolicyError(f"sb3: {name}: unreadable shape or bounds ({exc})") from exc
    if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int)):
        raise PolicyError(f"sb3: {name} must be one-dimensional, got shape {shape}")
    return shape[0], bounds[0], bounds[1]


def _class_name(entry: Any) -> str:
    """The class a serialized entry names, from its JSON text ('<class ...Tanh'>' -> Tanh)."""
    text = entry if isinstance(entry, str) else str((entry or {}).get("__init__", ""))
    found = re.findall(r"([A-Za-z_][A-Za-z0-9_]*)(?:'>|\.__init__)", text)
    return found[-1] if found else ""


def _sb3_architecture(meta: dict[str, Any], obs_dim: int, act_dim: int) -> dict[str, Any]:
    """What the zip's `data` says, checked: the policy class, the spaces, the activation."""
    policy_class = _class_name(meta.get("policy_class"))
    if policy_class != "ActorCriticPolicy":
        raise PolicyError(
            f"sb3: policy class {policy_class or '?'} is not supported; only ActorCriticPolicy "
            "(PPO, A2C with MlpPolicy)"
        )
    if meta.get("use_sde"):
        raise PolicyError("sb3: gSDE policies (use_sde=True) are not supported")
    kwargs = meta.get("policy_kwargs") or {}
    if not isinstance(kwargs, dict):
        raise PolicyError("sb3: policy_kwargs is not an object")
    for key in ("features_extractor_class", "squash_output"):
        if kwargs.get(key) not in (None, False) and "FlattenExtractor" not in str(kwargs[key]):
            raise PolicyError(f"sb3: policy_kwargs.{key} = {kwargs[key]!r:.60} is not supported")
    activation = _class_name(kwargs.get("activation_fn", "Tanh'>"))
    if activation not in ACTIVATIONS:
        raise PolicyError(f"sb3: activation_fn {activation or '?'} is not supported")
    obs_n, _, _ = _box(meta.get("observation_space"), "observation_space")
    act_n, low, high = _box(meta.get("action_space"), "action_space")
    if (obs_n, act_n) != (obs_dim, act_dim):
        raise PolicyError(
            f"sb3: the policy maps {obs_n} observations to {act_n} actions; the env has "
            f"{obs_dim} and {act_dim}"
        )
    if not (np.array_equal(low, -np.ones(act_n)) and np.array_equal(high, np.ones(act_n))):
        raise PolicyError("sb3: action_space must be [-1, 1] per axis (the tasks' control range)")
    return {"policy_class": policy_class, "activation_fn": activation}


def _sb3_layers(state: Any, obs_dim: int, act_dim: int) -> list[tuple[Any, Any]]:
    """(weight, bias) of the actor: mlp_extractor.policy_net's Linear layers, then action_net."""
    if not isinstance(state, dict):
        raise PolicyError("sb3: policy.pth is not a state dict")
    hidden = sorted(
        int(m.group(1))
        for k in state
        if (m := re.fullmatch(r"mlp_extractor\.policy_net\.(\d+)\.weight", str(k)))
    )
    names = [f"mlp_extractor.policy_net.{i}" for i in hidden] + ["action_net"]
    try:
        layers = [(state[f"{n}.weight"], state[f"{n}.bias"]) for n in names]
    except KeyError as exc:
        raise PolicyError(f"sb3: policy.pth lacks {exc.args[0]}") from exc
    width = obs_dim
    for (w, b), n in zip(layers, names, strict=True):
        if w.ndim != 2 or w.shape[1] != width or b.shape != (w.shape[0],):
            raise PolicyError(f"sb3: {n}: weight {tuple(w.shape)} does not follow {width} inputs")
        width = w.shape[0]
    if width != act_dim:
        raise PolicyError(f"sb3: action_net gives {width} actions; the env has {act_dim}")
    return layers


def sb3_actor(data: bytes, obs_dim: int, act_dim: int) -> tuple[Any, dict[str, Any], Any]:
    """(torch actor module, info, the zip's obs-norm JSON or None), never unpickling."""
    import torch

    members = _read_zip(data)
    for name in ("data", "policy.pth"):
        if name not in members:
            raise PolicyError(f"sb3: the zip has no {name!r} member (not an SB3 save?)")
    meta = _json(members["data"], "data")
    if not isinstance(meta, dict):
        raise PolicyError("sb3: data is not a JSON object")
    info = _sb3_architecture(meta, obs_dim, act_dim)
    try:
        state = torch.load(io.BytesIO(members["policy.pth"]), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for foreign or torn files
        raise PolicyError(
            f"sb3: policy.pth does not load with weights_only ({exc!s:.200})"
        ) from exc
    layers = _sb3_layers(state, obs_dim, act_dim)
    act = getattr(torch.nn, info["activation_fn"])
    modules: list[Any] = []
    for i, (w, b) in enumerate(layers):
        linear = torch.nn.Linear(w.shape[1], w.shape[0])
        with torch.no_grad():
            linear.weight.copy_(w.float())
            linear.bias.copy_(b.float())
        modules += [linear] if i == len(layers) - 1 else [linear, act()]
    info["net_arch"] = [int(w.shape[0]) for w, _ in layers[:-1]]
    norm = _json(members[OBS_NORM_MEMBER], OBS_NORM_MEMBER) if OBS_NORM_MEMBER in members else None
    return torch.nn.Sequential(*modules).eval(), info, norm


# --- ONNX and TorchScript -------------------------------------------------------------------


def _check_onnx(data: bytes) -> dict[str, Any]:
    """A self-contained standard ONNX model with one input; refused otherwise."""
    import onnx

    try:
        model = onnx.load_model_from_string(data)
        onnx.checker.check_model(model)
    except Exception as exc:  # onnx raises DecodeError, ValidationError, ...
        raise PolicyError(f"onnx: not a valid ONNX model ({exc!s:.200})") from exc
    tensors = list(model.graph.initializer)
    for node in model.graph.node:
        tensors += [a.t for a in node.attribute if a.HasField("t")]
    if any(t.data_location == onnx.TensorProto.EXTERNAL for t in tensors):
        raise PolicyError("onnx: the model refers to external data files; save it in one file")
    domains = {n.domain for n in model.graph.node} - {"", "ai.onnx", "ai.onnx.ml"}
    if domains:
        raise PolicyError(f"onnx: operators of custom domains {sorted(domains)}")
    initializers = {t.name for t in model.graph.initializer}
    inputs = [i.name for i in model.graph.input if i.name not in initializers]
    if len(inputs) != 1:
        raise PolicyError(f"onnx: expected one input (the observation), got {len(inputs)}")
    return {"opset": [int(o.version) for o in model.opset_import if o.domain in ("", "ai.onnx")]}


def _actor(data: bytes, fmt: str, obs_dim: int, act_dim: int) -> tuple[_Actor, dict, Any]:
    if fmt == "sb3":
        module, info, norm = sb3_actor(data, obs_dim, act_dim)
        return _TorchActor(module), info, norm
    if fmt == "onnx":
        info = _check_onnx(data)
        try:
            return _OnnxActor(data), info, None
        except Exception as exc:  # onnxruntime's own error types
            raise PolicyError(f"onnx: onnxruntime cannot load it ({exc!s:.200})") from exc
    if fmt == "torchscript":
        import torch

        try:
            module = torch.jit.load(io.BytesIO(data), map_location="cpu")
        except Exception as exc:  # torch raises many types
            raise PolicyError(f"torchscript: not a TorchScript module ({exc!s:.200})") from exc
        return _TorchActor(module.eval()), {}, None
    raise PolicyError(f"format: {fmt!r} is not one of {list(FORMATS)}")


def _check_outputs(actor: _Actor, fmt: str, obs_dim: int, act_dim: int) -> None:
    """Run a batch of 3 observations: (3, act_dim) finite actions, or a PolicyError saying why."""
    x = np.random.default_rng(0).standard_normal((3, obs_dim)).astype(np.float32)
    try:
        out = actor(x)
    except Exception as exc:  # whatever the model's runtime raises
        raise PolicyError(
            f"{fmt}: the model does not run on a batch of {obs_dim}-dim float32 observations "
            f"(is the batch axis dynamic?): {exc!s:.200}"
        ) from exc
    if out.shape != (3, act_dim):
        raise PolicyError(
            f"{fmt}: a batch of 3 observations gave actions of shape {out.shape}, "
            f"expected (3, {act_dim})"
        )
    if not np.isfinite(out).all():
        raise PolicyError(f"{fmt}: the model gives non-finite actions")


# --- the policy -----------------------------------------------------------------------------


@dataclass
class OutsidePolicy:
    """A loaded outside policy; picklable (its runtime is rebuilt from the bytes where sent)."""

    format: str
    data: bytes = field(repr=False)
    env_id: str
    obs_norm: ObsNorm | None
    info: dict[str, Any]
    sha256: str
    act_dim: int
    _actor: _Actor | None = field(default=None, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_actor": None}

    def act_raw(self, obs: np.ndarray) -> np.ndarray:
        """Mean actions (E, act_dim) float32, unclipped, for raw observations (E, obs_dim)."""
        if self._actor is None:
            obs_dim, act_dim = env_dims(self.env_id)
            self._actor = _actor(self.data, self.format, obs_dim, act_dim)[0]
        x = np.asarray(obs, np.float32) if self.obs_norm is None else self.obs_norm.apply(obs)
        return self._actor(x)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic actions clipped to [-1, 1], for one observation or a batch."""
        out = np.clip(self.act_raw(np.atleast_2d(obs)), -1.0, 1.0)
        return out[0] if np.ndim(obs) == 1 else out

    def describe(self) -> dict[str, Any]:
        """What results.json records of the policy."""
        return {
            "format": self.format,
            "sha256": self.sha256,
            "size": len(self.data),
            "env_id": self.env_id,
            "obs_norm": None if self.obs_norm is None else self.obs_norm.to_dict(),
            **self.info,
        }


def load_policy(
    data: bytes, fmt: str, env_id: str, obs_norm: dict[str, Any] | None = None
) -> OutsidePolicy:
    """Load and check a policy file's bytes for env_id; PolicyError names what is wrong."""
    if fmt not in FORMATS:
        raise PolicyError(f"format: {fmt!r} is not one of {list(FORMATS)}")
    obs_dim, act_dim = env_dims(env_id)
    if not data:
        raise PolicyError(f"{fmt}: the file is empty")
    if len(data) > MAX_POLICY_BYTES:
        raise PolicyError(f"{fmt}: {len(data)} bytes, more than {MAX_POLICY_BYTES}")
    try:
        actor, info, member_norm = _actor(data, fmt, obs_dim, act_dim)
    except PolicyError:
        raise
    except Exception as exc:  # a malformed file may break any step: say so, never crash
        raise PolicyError(f"{fmt}: unreadable ({type(exc).__name__}: {exc!s:.200})") from exc
    if obs_norm is not None and member_norm is not None:
        raise PolicyError(f"observation normalization given twice (and in {OBS_NORM_MEMBER})")
    given = obs_norm if obs_norm is not None else member_norm
    norm = None if given is None else ObsNorm.from_dict(given, obs_dim)
    _check_outputs(actor, fmt, obs_dim, act_dim)
    digest = hashlib.sha256(data).hexdigest()
    return OutsidePolicy(fmt, data, env_id, norm, info, digest, act_dim, actor)


def load_policy_file(
    path: str, fmt: str, env_id: str, obs_norm_path: str | None = None
) -> OutsidePolicy:
    """`load_policy` of a file (and of a JSON file of its observation normalization)."""
    import os

    if os.path.getsize(path) > MAX_POLICY_BYTES:
        raise PolicyError(f"{fmt}: {path} is larger than {MAX_POLICY_BYTES} bytes")
    with open(path, "rb") as f:
        data = f.read()
    norm = None
    if obs_norm_path is not None:
        with open(obs_norm_path) as f:
            try:
                norm = json.load(f)
            except ValueError as exc:
                raise PolicyError(f"observation normalization: not JSON ({exc})") from exc
    return load_policy(data, fmt, env_id, norm)


def identity_or(norm: ObsNorm | None, obs_dim: int) -> Any:
    """The RunningNormalizer the evaluation's adversaries read observations through: the
    policy's own normalization where it has one, else raw observations."""
    from worker.rl.networks import RunningNormalizer

    if norm is None:
        return RunningNormalizer.identity(obs_dim)
    out = RunningNormalizer(obs_dim, clip=norm.clip, eps=norm.epsilon)
    out.mean, out.var = norm.mean.copy(), norm.var.copy()
    return out


@dataclass
class OutsideAgent:
    """What the evaluator needs of an agent, for an outside policy."""

    policy: OutsidePolicy
    normalizer: Any
    """worker.rl.networks.RunningNormalizer: what the adversaries see (not the policy)."""
    config: Any
    """worker.rl.config.TrainConfig: the env's defaults (horizon, bodies, bound, the
    worst adversary's network and optimizer)."""
    iteration: None = None

    @classmethod
    def of(cls, policy: OutsidePolicy) -> OutsideAgent:
        from worker.rl.config import TrainConfig

        obs_dim, _ = env_dims(policy.env_id)
        config = TrainConfig(env_id=policy.env_id).validate()
        return cls(policy, identity_or(policy.obs_norm, obs_dim), config)
