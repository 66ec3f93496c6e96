"""Conditional denoising diffusion over normalized action chunks: the training loss and the
sampler, shared by Diffusion Policy and DP3 (they differ only in how they build the
condition and in the scheduler settings)."""

from __future__ import annotations

from typing import Any

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from torch import Tensor, nn

from tacvla.baselines.config import NoiseConfig, UnetConfig
from tacvla.baselines.unet1d import ConditionalUnet1D
from tacvla.model.policy import TacVLAPolicyModel
from tacvla.model.sampler import flow_times


def make_scheduler(config: NoiseConfig) -> Any:
    """The diffusers scheduler the public configs use (diffusion_policy / DP3 yaml files):
    a `DDPMScheduler` or a `DDIMScheduler` (typed Any: diffusers' mixins are untyped)."""
    common = dict(
        num_train_timesteps=config.train_steps,
        beta_start=1e-4,  # ignored by squaredcos_cap_v2, kept for the linear schedules
        beta_end=2e-2,
        beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample,
        prediction_type=config.prediction_type,
    )
    if config.scheduler == "ddpm":
        return DDPMScheduler(variance_type="fixed_small", **common)
    if config.scheduler == "ddim":
        return DDIMScheduler(set_alpha_to_one=True, steps_offset=0, **common)
    raise ValueError(f"noise scheduler must be 'ddpm' or 'ddim', got {config.scheduler!r}")


class DiffusionHead(nn.Module):
    """A `ConditionalUnet1D` trained to denoise (B, H, A) chunks in [-1, 1] given a global
    condition (B, G)."""

    def __init__(
        self, action_dim: int, horizon: int, cond_dim: int, unet: UnetConfig, noise: NoiseConfig
    ) -> None:
        super().__init__()
        self.action_dim, self.horizon, self.noise_config = action_dim, horizon, noise
        self.unet = ConditionalUnet1D(
            action_dim,
            cond_dim,
            down_dims=unet.down_dims,
            step_embed_dim=unet.step_embed_dim,
            kernel_size=unet.kernel_size,
            groups=unet.groups,
        )
        self.scheduler = make_scheduler(noise)

    def loss(self, actions: Tensor, cond: Tensor, valid: Tensor) -> Tensor:
        """Mean squared error of the prediction on the steps where `valid` (B, H) is True.

        actions (B, H, A) normalized, cond (B, G). Padded steps (past an episode's end)
        contribute nothing, so repeated last actions do not teach the policy to stall.
        """
        batch, horizon, _ = actions.shape
        # The U-Net convolves over time, so whatever sits in padded slots would leak into the
        # valid steps' predictions: overwrite them with the last valid action (the dataset
        # pads that way too), which makes the loss independent of the padded values.
        step_index = torch.arange(horizon, device=actions.device)
        last_valid = torch.where(valid, step_index, 0).amax(dim=1)  # (B,)
        last_action = actions[torch.arange(batch, device=actions.device), last_valid]  # (B, A)
        actions = torch.where(valid[..., None], actions, last_action[:, None])
        prediction, target = self._prediction_and_target(actions, cond)
        weight = valid.to(actions.dtype)[..., None]  # (B, H, 1)
        squared = (prediction - target).square() * weight
        return squared.sum() / (weight.sum() * self.action_dim).clamp_min(1.0)

    def _prediction_and_target(self, actions: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
        """The U-Net's output on a training chunk and what `objective` makes it regress."""
        batch, objective = actions.shape[0], self.noise_config.objective
        if objective == "regression":
            return self.unet(torch.zeros_like(actions), self._zero_steps(cond), cond), actions
        noise = torch.randn_like(actions)
        if objective == "flow":  # TacVLA's flow matching (`TacVLAPolicyModel.compute_loss`)
            time = TacVLAPolicyModel.sample_flow_time(batch).to(actions.device)
            t = time[:, None, None]
            noisy = t * noise + (1 - t) * actions
            return self.unet(noisy, time * self.noise_config.train_steps, cond), noise - actions
        steps = torch.randint(
            0, self.noise_config.train_steps, (batch,), device=actions.device, dtype=torch.long
        )
        noisy = self.scheduler.add_noise(actions, noise, steps)  # (B, H, A)
        target = noise if self.noise_config.prediction_type == "epsilon" else actions
        return self.unet(noisy, steps, cond), target

    @staticmethod
    def _zero_steps(cond: Tensor) -> Tensor:
        return torch.zeros(cond.shape[0], dtype=torch.long, device=cond.device)

    @torch.no_grad()
    def sample(self, cond: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """(B, G) condition -> (B, H, A) normalized chunk, by reverse diffusion from noise
        (or as `noise_config.objective` says).

        With the same `generator` state the result is the same (DDPM draws its step noise
        from it; DDIM with eta = 0 draws none)."""
        shape = (cond.shape[0], self.horizon, self.action_dim)
        objective = self.noise_config.objective
        if objective == "regression":
            zeros = torch.zeros(shape, device=cond.device, dtype=cond.dtype)
            return self.unet(zeros, self._zero_steps(cond), cond)
        sample = torch.randn(shape, generator=generator, device=cond.device, dtype=cond.dtype)
        if objective == "flow":  # Euler from t = 1 (noise) to t = 0, as TacVLA samples
            sample = self.noise_config.sampling_noise_scale * sample
            steps = self.noise_config.inference_steps
            for t in flow_times(steps):
                time = torch.full((shape[0],), t * self.noise_config.train_steps)
                sample = sample - self.unet(sample, time.to(cond.device), cond) / steps
            return sample
        self.scheduler.set_timesteps(self.noise_config.inference_steps, device=cond.device)
        for step in self.scheduler.timesteps:
            steps = step.expand(shape[0]).to(cond.device)
            prediction = self.unet(sample, steps, cond)
            sample = self.scheduler.step(prediction, step, sample, generator=generator).prev_sample
        return sample
