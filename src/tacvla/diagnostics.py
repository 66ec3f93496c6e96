"""Diagnostic policies: the top rung of `results/diagnosis/`, never benchmarked.

`PrivilegedMLP` regresses the action chunk from what no deployed policy has: the object's
pose read from the simulator (`keys.ENVIRONMENT_STATE`), beside the robot state and the
tactile map. With the same demonstrations, chunk length and broker as the benchmarked
methods, its success rate is the upper bound of the data and of the action interface: if
it fails, the demonstrations, the action representation or the chunk execution are at
fault, not perception.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from tacvla import keys
from tacvla.checkpoint import load_checkpoint, save_checkpoint
from tacvla.interface import InferResult
from tacvla.model.normalize import Normalizer
from tacvla.model.policy import TacVLAPolicyModel, sincos_time_embedding
from tacvla.model.preprocess import as_tensor
from tacvla.sim.spaces import STATE_NAMES


@dataclass(frozen=True)
class PrivilegedMLPConfig:
    action_horizon: int = 10
    hidden_dim: int = 512
    depth: int = 3  # hidden layers
    # "mse": regress the chunk (one answer per state: it averages the expert's modes).
    # "flow": TacVLA's objective on the same MLP (noisy chunk and flow time in, velocity
    # out; pi0.5's time distribution and 10 Euler steps), which separates what flow
    # matching and its sampler cost from what TacVLA's transformer costs.
    objective: Literal["mse", "flow"] = "mse"
    time_dim: int = 32  # sin-cos flow-time features ("flow" only)
    # "flow": sampling starts from this x N(0, I); 1 is as trained, 0 is what the benchmark's
    # TacVLA family samples from (`ModelConfig.sampling_noise_scale`). Evaluation can set it.
    sampling_noise_scale: float = 1.0
    # The robot-state values the MLP reads, by `tacvla.sim.STATE_NAMES` (None: all 17): a
    # probe of which inputs a policy keys its decisions on (the whole state is still fed).
    state_names: tuple[str, ...] | None = None
    # Frames of history in (the dataset and the chunk policy keep them): 2 gives the MLP the
    # velocities one frame lacks, as Diffusion Policy's and DP3's two frames give them.
    n_obs_steps: int = 1

    def __post_init__(self) -> None:
        if self.state_names is None:
            return
        names = tuple(self.state_names)  # JSON gives a list
        unknown = sorted(set(names) - set(STATE_NAMES))
        if not names or unknown:
            raise ValueError(f"state_names: a non-empty subset of {STATE_NAMES}, not {names}")
        object.__setattr__(self, "state_names", names)


class PrivilegedMLP(nn.Module):
    """MLP: (state, object pose, tactile map), all normalized -> (H, A) action chunk, trained
    by `objective` on normalized actions over the chunk steps inside the episode."""

    def __init__(self, config: PrivilegedMLPConfig, stats: Mapping[str, Any]) -> None:
        super().__init__()
        self.config = config
        self.stats = {
            k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()
        }
        self.state_normalizer = Normalizer(keys.STATE, stats, "quantile")
        self.pose_normalizer = Normalizer(keys.ENVIRONMENT_STATE, stats, "quantile")
        self.tactile_normalizer = Normalizer(keys.TACTILE, stats, "quantile", reduce=True)
        self.action_normalizer = Normalizer(keys.ACTION, stats, "quantile")
        self.action_dim = self.action_normalizer.dim
        names = config.state_names or STATE_NAMES
        self.state_columns = [STATE_NAMES.index(name) for name in names]
        inputs = len(self.state_columns) + self.pose_normalizer.dim
        inputs = config.n_obs_steps * (inputs + int(np.prod(keys.TACTILE_SHAPE)))
        self.chunk_size = config.action_horizon * self.action_dim
        if config.objective == "flow":
            inputs += self.chunk_size + config.time_dim
        layers: list[nn.Module] = []
        for _ in range(config.depth):
            layers += [nn.Linear(inputs, config.hidden_dim), nn.LayerNorm(config.hidden_dim)]
            layers.append(nn.GELU())
            inputs = config.hidden_dim
        layers.append(nn.Linear(inputs, config.action_horizon * self.action_dim))
        self.net = nn.Sequential(*layers)

    @property
    def device(self) -> torch.device:
        return self.action_normalizer.offset.device

    def set_sampling_noise_scale(self, scale: float) -> None:
        """Sample a flow-trained MLP from `scale` x N(0, I) from now on."""
        if self.config.objective != "flow":
            raise ValueError(
                f"an MLP trained by {self.config.objective!r} does not sample from flow noise"
            )
        self.config = replace(self.config, sampling_noise_scale=scale)

    def _features(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """(B, T x (S + E + 120)): each of the T frames' normalized state (the configured
        values), pose and tactile map; a batch of one frame has no T axis."""
        device = self.device
        state = self.state_normalizer.normalize(as_tensor(batch, keys.STATE, device).float())
        pose = self.pose_normalizer.normalize(as_tensor(batch, keys.ENVIRONMENT_STATE, device))
        tactile = self.tactile_normalizer.normalize(as_tensor(batch, keys.TACTILE, device))
        frames = [state[..., self.state_columns], pose.float(), tactile.flatten(-2).float()]
        features = torch.cat(frames, dim=-1)
        return features if self.config.n_obs_steps == 1 else features.flatten(1)

    def _head(self, features: torch.Tensor, noisy=None, time=None) -> torch.Tensor:
        """(B, H, A): the chunk ("mse") or the flow's velocity at (noisy, time) ("flow")."""
        if self.config.objective == "flow":
            embedded = sincos_time_embedding(time, self.config.time_dim)
            features = torch.cat([features, noisy.flatten(1), embedded], dim=-1)
        return self.net(features).unflatten(-1, (self.config.action_horizon, self.action_dim))

    def compute_loss(self, batch: Mapping[str, Any]) -> torch.Tensor:
        device = self.device
        target = self.action_normalizer.normalize(as_tensor(batch, keys.ACTION, device))
        valid = torch.ones(target.shape[:2], dtype=torch.bool, device=device)  # (B, H)
        if keys.ACTION_IS_PAD in batch:
            valid = ~as_tensor(batch, keys.ACTION_IS_PAD, device).bool()
        features = self._features(batch)
        if self.config.objective == "flow":  # TacVLA's flow matching (model.policy)
            noise = torch.randn_like(target)
            time = TacVLAPolicyModel.sample_flow_time(len(target)).to(device)
            t = time[:, None, None]
            predicted = self._head(features, t * noise + (1 - t) * target, time)
            target = noise - target
        else:
            predicted = self._head(features)
        error = ((predicted - target) ** 2).mean(dim=-1)  # (B, H)
        return (error * valid).sum() / valid.sum().clamp_min(1)

    @torch.no_grad()
    def sample_actions(self, batch: Mapping[str, Any], steps: int = 10) -> torch.Tensor:
        """(B, H, A) chunks; "flow" starts from `config.sampling_noise_scale * N(0, I)`."""
        features = self._features(batch)
        if self.config.objective == "mse":
            return self.action_normalizer.unnormalize(self._head(features))
        shape = (len(features), self.config.action_horizon, self.action_dim)
        x = self.config.sampling_noise_scale * torch.randn(shape)
        for i in range(steps):  # Euler from t = 1 (noise) to t = 0, as TacVLA samples
            time = torch.full((len(features),), 1.0 - i / steps)
            x = x - self._head(features, x, time) / steps
        return self.action_normalizer.unnormalize(x)


class PrivilegedChunkPolicy:
    """`PrivilegedMLP` behind `interface.ChunkPolicy` (one raw frame in, one chunk out). With
    `n_obs_steps` > 1 it keeps the last frames, `observe`d or inferred on, the first frame
    of an episode standing in for the missing past (as the dataset repeats it)."""

    def __init__(self, model: PrivilegedMLP) -> None:
        self.model = model.eval()
        self._history: deque[dict[str, np.ndarray]] = deque(maxlen=model.config.n_obs_steps)

    @property
    def metadata(self) -> dict[str, Any]:
        spec = {
            keys.STATE: {"shape": [self.model.state_normalizer.dim], "dtype": "float32"},
            keys.ENVIRONMENT_STATE: {"shape": [self.model.pose_normalizer.dim], "dtype": "float32"},
            keys.TACTILE: {"shape": list(keys.TACTILE_SHAPE), "dtype": "float32"},
        }
        return {
            "action_horizon": self.model.config.action_horizon,
            "action_dim": self.model.action_dim,
            "n_obs_steps": self.model.config.n_obs_steps,
            "observation_spec": spec,
            "method": "privileged_mlp",
        }

    def reset(self) -> None:
        self._history.clear()

    def observe(self, observation: Mapping[str, Any]) -> None:
        """Add one frame to the history without inferring."""
        frame = {
            key: np.asarray(observation[key])
            for key in (keys.STATE, keys.ENVIRONMENT_STATE, keys.TACTILE)
            if key in observation
        }
        if not self._history:  # episode start: the first frame stands in for the past
            self._history.extend([frame] * (self.model.config.n_obs_steps - 1))
        self._history.append(frame)

    def infer(self, observation: Mapping[str, Any]) -> InferResult:
        self.observe(observation)
        frames = list(self._history)
        if self.model.config.n_obs_steps == 1:
            batch = {key: value[None] for key, value in frames[0].items()}
        else:
            batch = {key: np.stack([f[key] for f in frames])[None] for key in frames[-1]}
        chunk = self.model.sample_actions(batch)[0]  # (H, A)
        return {
            "actions": chunk.cpu().numpy().astype(np.float32),
            "contact": False,
            "tactile_activity": 0.0,
        }


def build_privileged_mlp(
    config_name: str, stats: Mapping[str, Any], **overrides: Any
) -> PrivilegedMLP:
    """`config_name` must be "default" (the only config); overrides set config fields."""
    return PrivilegedMLP(privileged_mlp_config(config_name, overrides), stats)


def privileged_mlp_config(config_name: str, overrides: Mapping[str, Any]) -> PrivilegedMLPConfig:
    """The one config, "default", with `overrides` set on its fields."""
    if config_name != "default":
        raise ValueError(f"privileged_mlp has one config, 'default'; got {config_name!r}")
    return PrivilegedMLPConfig(**overrides)


def save_privileged_mlp(model: PrivilegedMLP, directory: Path) -> Path:
    payload = {"config": asdict(model.config), "stats": model.stats}
    return save_checkpoint(directory, model.state_dict(), payload)


def load_privileged_mlp(directory: Path) -> PrivilegedMLP:
    tensors, payload = load_checkpoint(directory)
    model = PrivilegedMLP(PrivilegedMLPConfig(**payload["config"]), payload["stats"])
    model.load_state_dict(tensors, strict=True)
    return model.eval()
