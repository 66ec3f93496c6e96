"""`DiffusionChunkPolicy`: a trained Diffusion Policy or DP3 behind `interface.ChunkPolicy`.

The models condition on the last T = n_obs_steps frames, so the wrapper keeps them. At an
episode start the first frame stands in for the missing past (the dataset repeats it the
same way). The history must hold consecutive frames, as in training: a caller that executes
several actions per chunk (an action-chunk broker) should pass the frames it does not infer
on to `observe`, otherwise the two frames the model sees are `execute_steps` apart.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from tacvla import keys
from tacvla.baselines.policy import DiffusionBaseline, checked_tensor
from tacvla.contact_rule import METADATA_KEY
from tacvla.interface import InferResult


class DiffusionChunkPolicy:
    """One raw frame per `infer` call -> the predicted (H, A) chunk in robot units, starting
    at the current frame. `execute_steps` (by default the config's: Diffusion Policy's 8 of
    16) is what a broker should run of each chunk; it is published in `metadata`.

    Sampling draws from a generator seeded with `seed` at construction and at every
    `reset`, so an episode replayed with the same observations gets the same actions.
    """

    def __init__(
        self,
        model: DiffusionBaseline,
        execute_steps: int | None = None,
        seed: int = 0,
    ) -> None:
        if execute_steps is None:  # the config's own (Diffusion Policy's published 8 of 16)
            execute_steps = model.config.execute_steps
        if not 1 <= execute_steps <= model.horizon:
            raise ValueError(f"execute_steps must be in [1, {model.horizon}], got {execute_steps}")
        self.model = model.eval()
        self.execute_steps, self.seed = execute_steps, seed
        # No gate: the training data's rule only counts the activity reported per chunk.
        self.contact_rule = model.config.tactile.contact_rule
        self._device = next(model.parameters()).device
        self._history: deque[dict[str, torch.Tensor]] = deque(maxlen=model.n_obs_steps)
        self._generator = torch.Generator(device=self._device)
        self._prompt = ""
        self.reset()

    @property
    def metadata(self) -> dict[str, Any]:
        spec = {
            key: {"shape": [s if s is not None else -1 for s in shape], "dtype": _dtype_name(dtype)}
            for key, (shape, dtype) in self.model.frame_spec().items()
        }
        return {
            "action_horizon": self.model.horizon,
            "execute_steps": self.execute_steps,
            "action_dim": self.model.action_dim,
            "n_obs_steps": self.model.n_obs_steps,
            "prompt": self._prompt,
            "method": self.model.config.method,
            "observation_spec": spec,  # -1: any size (images are resized inside)
            METADATA_KEY: self.contact_rule.as_dict(),
        }

    def reset(self) -> None:
        self._history.clear()
        self._generator.manual_seed(self.seed)

    def observe(self, observation: Mapping[str, Any]) -> None:
        """Add one frame to the history without sampling (validated like `infer`)."""
        frame = {
            key: checked_tensor(observation, key, shape, self._device, dtype)
            for key, (shape, dtype) in self.model.frame_spec().items()
        }
        if not self._history:  # episode start: the first frame stands in for the past
            self._history.extend([frame] * (self.model.n_obs_steps - 1))
        self._history.append(frame)
        if keys.PROMPT in observation:
            self._prompt = str(observation[keys.PROMPT])

    def infer(self, observation: Mapping[str, Any]) -> InferResult:
        self.observe(observation)
        batch = {
            key: torch.stack([frame[key] for frame in self._history])[None]  # (1, T, ...)
            for key in self.model.frame_spec()
        }
        chunk = self.model.sample_actions(batch, generator=self._generator)[0]  # (H, A)
        tactile = self._history[-1][keys.TACTILE]
        return {
            "actions": chunk.cpu().numpy().astype(np.float32),
            "contact": False,
            "tactile_activity": float(self.contact_rule.activity(tactile)),
        }


def _dtype_name(dtype: torch.dtype) -> str:
    return str(dtype).removeprefix("torch.")
