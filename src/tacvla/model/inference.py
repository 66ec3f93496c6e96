"""`TacVLAChunkPolicy`: one raw observation frame in, one action chunk out (the
`tacvla.interface.ChunkPolicy` that evaluation, the server and the robot call).

The contact flag goes through an optional debouncer (off by default) and then overrides the
model's detector for that frame. When the gate is closed the tactile tokens are left out of
the sequence entirely (`drop_closed_tactile`), which gives the same actions as keeping them
masked, to float rounding, and skips their cost.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from tacvla import keys
from tacvla.contact_rule import METADATA_KEY
from tacvla.interface import InferResult
from tacvla.methods import POSITION_STEPS_KEY, exported_position_steps
from tacvla.model.build import build_policy_model, load_pretrained
from tacvla.model.fakes import fake_stats
from tacvla.model.policy import TacVLAPolicyModel
from tacvla.model.preprocess import as_tensor
from tacvla.model.tactile import ContactDebouncer


class TacVLAChunkPolicy:
    """Wraps a `TacVLAPolicyModel` for single-frame inference.

    prompt: used when an observation carries no `keys.PROMPT`. debounce_on / debounce_off:
    consecutive frames needed to switch the contact flag on / off (1 = no debouncing).
    compiled: denoise through `torch.compile` (`TacVLAPolicyModel.sample`): faster per chunk
    once the first chunk has compiled, for a server that runs for long. seed: the flow's
    noise comes from a generator seeded with it at `reset`, as the diffusion baselines' does:
    an episode samples the same chunks in any process, whatever else drew random numbers.
    position_steps: where its position actions start, as its demonstrations' did
    (`tacvla.sim.env.POSITION_STEPS`), published in the metadata for the robot's controller;
    None: not known (a checkpoint that records none).
    """

    def __init__(
        self,
        model: TacVLAPolicyModel,
        prompt: str | None = None,
        num_steps: int | None = None,
        debounce_on: int = 1,
        debounce_off: int = 1,
        drop_closed_tactile: bool = True,
        compiled: bool = False,
        seed: int = 0,
        position_steps: str | None = None,
    ) -> None:
        self.model = model.eval()
        self.position_steps = position_steps
        self.seed = seed
        self._generator = torch.Generator(model.device).manual_seed(seed)
        self.compiled = compiled
        self.prompt = prompt
        self.num_steps = num_steps
        self.drop_closed_tactile = drop_closed_tactile
        self.debouncer = ContactDebouncer(debounce_on, debounce_off)

    @property
    def metadata(self) -> dict[str, Any]:
        config = self.model.config
        resolution = config.vision.image_size
        spec: dict[str, dict[str, Any]] = {
            keys.image_key(cam): {"shape": [resolution, resolution, 3], "dtype": "uint8"}
            for cam in config.cameras
        }
        spec[keys.STATE] = {"shape": [self.model.state_dim], "dtype": "float32"}
        if self.model.environment_normalizer is not None:  # diagnostic models only
            dim = self.model.environment_normalizer.dim
            spec[keys.ENVIRONMENT_STATE] = {"shape": [dim], "dtype": "float32"}
        metadata: dict[str, Any] = {
            "action_horizon": config.action_horizon,
            "action_dim": self.model.action_dim,
            "prompt": self.prompt,
            "observation_spec": spec,
            "model_config": config.name,
            "tactile_mode": config.tactile_mode,
        }
        if self.position_steps is not None:
            metadata[POSITION_STEPS_KEY] = self.position_steps
        if config.tactile_mode != "none":
            spec[keys.TACTILE] = {"shape": list(keys.TACTILE_SHAPE), "dtype": "float32"}
            # The rule its gate was trained with, for `contact_rule.check_pad_rule`.
            metadata[METADATA_KEY] = config.tactile.contact_rule.as_dict()
        return metadata

    def reset(self) -> None:
        self.debouncer.reset()
        self._generator.manual_seed(self.seed)

    def infer(
        self, observation: Mapping[str, Any], noise: torch.Tensor | None = None
    ) -> InferResult:
        """`observation`: one frame (no batch axis) keyed by `tacvla.keys`; images may have
        any size (they are resized with padding). `noise`: (1, H, A_max) or None (drawn).
        Raises ValueError naming a bad key."""
        return self.infer_batch([observation], noise)[0]

    @torch.no_grad()
    def infer_batch(
        self, observations: Sequence[Mapping[str, Any]], noise: torch.Tensor | None = None
    ) -> list[InferResult]:
        """Several frames (several robots, one each) in one forward pass: result i is what
        `infer(observations[i])` gives with the same noise, to float rounding (prompts of
        different lengths are padded and masked; a closed gate's tactile tokens are masked
        rather than dropped unless every gate is closed). Every frame must carry the same
        keys with the same array shapes. `noise`: (B, H, A_max) or None. The debouncer,
        if on, sees the frames in order, as consecutive `infer` calls would."""
        if not observations:
            return []
        prompts = []
        for observation in observations:
            prompt = observation.get(keys.PROMPT, self.prompt)
            if not isinstance(prompt, str):
                raise ValueError(
                    f"{keys.PROMPT}: expected a str in the observation or a default prompt, "
                    f"got {type(prompt).__name__}"
                )
            prompts.append(prompt)
        batch: dict[str, Any] = {keys.PROMPT: prompts}
        array_keys = [key for key in observations[0] if key != keys.PROMPT]
        for key in array_keys:
            try:
                batch[key] = np.stack([np.asarray(o[key]) for o in observations])
            except (KeyError, ValueError) as exc:
                shapes = [np.shape(o[key]) if key in o else None for o in observations]
                raise ValueError(
                    f"{key}: frames of one batch must share keys and shapes, got {shapes}"
                ) from exc
        device = self.model.device
        contact = activity = None
        if keys.TACTILE in batch:
            tactile = as_tensor(batch, keys.TACTILE, device)  # (B, 15, 8)
            if tactile.shape[1:] != keys.TACTILE_SHAPE:
                raise ValueError(
                    f"{keys.TACTILE}: expected shape {keys.TACTILE_SHAPE}, "
                    f"got {tuple(tactile.shape[1:])}"
                )
            detected, activity = self.model.contact_detector(tactile)
            flags = [self.debouncer.update(bool(flag)) for flag in detected]
            contact = torch.tensor(flags, device=device)
        prefix = batch.pop(keys.ACTION_PREFIX, None)  # the broker's commit_steps, if any
        action_prefix = None if prefix is None else torch.as_tensor(prefix, device=device)
        obs = self.model.make_observation(batch, contact=contact)
        sample = self.model.sample(
            obs,
            noise,
            num_steps=self.num_steps,
            drop_closed_tactile=self.drop_closed_tactile,
            compiled=self.compiled,
            action_prefix=action_prefix,
            generator=self._generator,
        )
        actions = sample.actions.float().cpu().numpy()  # (B, H, A)
        results: list[InferResult] = []
        for i in range(len(observations)):
            result: InferResult = {
                "actions": actions[i],
                "contact": self.model.gate is not None and bool(sample.contact[i]),
                "tactile_activity": 0.0 if activity is None else float(activity[i]),
            }
            if self.model.gate is not None:
                # InferResult's optional key: the gate's weight g (0 / 1 in the binary
                # modes, in [0, 1] if graded). Readers of the required keys are unaffected.
                result["gate"] = float(sample.gate[i])
            results.append(result)
        return results


def load_policy(
    checkpoint_dir: str | Path, device: str = "cpu", **kwargs: Any
) -> TacVLAChunkPolicy:
    """A `TacVLAChunkPolicy` for a checkpoint written by `save_pretrained`, publishing where
    its position actions start when its export records it (`Method.export`)."""
    steps = exported_position_steps(checkpoint_dir)
    return TacVLAChunkPolicy(
        load_pretrained(checkpoint_dir, device), position_steps=steps, **kwargs
    )


def random_policy(
    config_name: str,
    state_dim: int,
    action_dim: int,
    prompt: str | None = None,
    seed: int = 0,
    **overrides: Any,
) -> TacVLAChunkPolicy:
    """A randomly initialized policy (no weights read), e.g. for `tacvla serve --random-init`;
    its normalization statistics span [-1, 1] for state and actions."""
    torch.manual_seed(seed)
    model = build_policy_model(config_name, fake_stats(state_dim, action_dim), **overrides)
    return TacVLAChunkPolicy(model, prompt=prompt)
