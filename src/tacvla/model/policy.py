"""`TacVLAPolicyModel`: prefix/suffix embedding, the flow-matching loss and Euler sampling
with a prefix KV cache (pi0.5 semantics, openpi: pi0.py; plus the gated tactile tokens).

Sequence: prefix = [image tokens per camera, prompt tokens, the state token (config
`state_input="token"` only; pi0.5 writes the state into the prompt), 36 tactile tokens]
(all ar = 0, bidirectional), suffix = H action tokens (ar = 1 on the first: they see the
whole prefix and each other, the prefix never sees them). The tactile tokens always hold
their slots, so the action tokens' RoPE positions do not depend on contact; with the gate
closed they are zeroed and unattendable, or (inference fast path, `drop_closed_tactile`)
left out entirely with the positions after them unchanged, which gives the same actions.

Top-level parameter names (besides `paligemma_with_expert.*`, see backbone.py / expert.py):
`action_in_proj`, `action_out_proj`, `time_mlp_in`, `time_mlp_out` as in pi05_base, and ours,
`tactile_encoder.*`, `state_proj` (the state token) and `pose_head` (the training-only pose
regressor, `config.pose_auxiliary_weight`). Normalization statistics are buffers
under `*_normalizer`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from tacvla import keys
from tacvla.model.attention import attention_mask, positions_from_valid
from tacvla.model.backbone import FrozenCNNTower
from tacvla.model.configs import ModelConfig
from tacvla.model.expert import sincos_time_embedding
from tacvla.model.gate import ContactGate
from tacvla.model.normalize import Normalizer, Stats
from tacvla.model.observation import Observation, check_finite
from tacvla.model.preprocess import as_tensor, make_observation, pad_last
from tacvla.model.sampler import Inpainting, denoise, fill_kv_cache, flow_times
from tacvla.model.tactile import ContactDetector, TactileEncoder, shift_rows
from tacvla.model.tokenizer import PromptTokenizer, make_tokenizer
from tacvla.model.transformer import PaliGemmaWithExpert


@dataclass(frozen=True)
class Prefix:
    """The embedded prefix: tokens (B, P, D), attendable (B, P) (padding and closed-gate
    tokens False), positions (B, P), next_position (B,) = first position after the prefix
    (dropped tactile slots included), contact (B,) bool, activity (B,) taxels above threshold,
    gate (B,) the gate's weight g (0 / 1, graded in [0, 1]; 0 without tactile tokens),
    key_bias (B, P) additive attention logits per key (graded gate) or None."""

    tokens: torch.Tensor
    attendable: torch.Tensor
    positions: torch.Tensor
    next_position: torch.Tensor
    contact: torch.Tensor
    activity: torch.Tensor
    gate: torch.Tensor
    key_bias: torch.Tensor | None = None
    state: torch.Tensor | None = None  # (B, S), for the action tokens (state_input "expert")
    state_token_index: int | None = None  # the state token's place (state_input "token")

    def padded_key_bias(self, extra: int) -> torch.Tensor | None:
        """(B, P + extra) key bias with zeros for `extra` keys after the prefix, or None."""
        return None if self.key_bias is None else F.pad(self.key_bias, (0, extra))


@dataclass(frozen=True)
class Sample:
    """Sampled chunks: actions (B, H, A) un-normalized, contact (B,), activity (B,),
    gate (B,) the gate's weight g."""

    actions: torch.Tensor
    contact: torch.Tensor
    activity: torch.Tensor
    gate: torch.Tensor


class TacVLAPolicyModel(nn.Module):
    """TacVLA (and, by `config.tactile_mode`, its ablations); a `tacvla.interface.PolicyModel`.

    `stats` are LeRobot-style statistics; the real state and action dimensions are read from
    them (`keys.STATE`, `keys.ACTION`) and padded to the config's maximum dimensions.
    """

    def __init__(self, config: ModelConfig, stats: Stats) -> None:
        super().__init__()
        self.config = config
        # Plain JSON values (numpy arrays and scalars become lists of floats / ints), so
        # `save_pretrained` can write stats computed by `tacvla.data` as they come.
        self.stats = {
            k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()
        }
        mode = config.normalization
        self.state_normalizer = Normalizer(keys.STATE, stats, mode)
        self.action_normalizer = Normalizer(keys.ACTION, stats, mode)
        self.state_dim, self.action_dim = self.state_normalizer.dim, self.action_normalizer.dim
        self.environment_normalizer: Normalizer | None = None
        model_state_dim = self.state_dim  # what the model reads as its state
        if config.privileged_state:
            self.environment_normalizer = Normalizer(keys.ENVIRONMENT_STATE, stats, mode)
            model_state_dim += self.environment_normalizer.dim
        for name, dim, limit in (
            (keys.STATE, model_state_dim, config.max_state_dim),
            (keys.ACTION, self.action_dim, config.max_action_dim),
        ):
            if dim > limit:
                raise ValueError(f"{name}: dimension {dim} exceeds the config's maximum {limit}")

        self.paligemma_with_expert = PaliGemmaWithExpert(config)
        width, expert_width = config.language.width, config.expert.width
        self.action_in_proj = nn.Linear(config.max_action_dim, expert_width)
        self.action_out_proj = nn.Linear(expert_width, config.max_action_dim)
        self.time_mlp_in = nn.Linear(expert_width, expert_width)
        self.time_mlp_out = nn.Linear(expert_width, expert_width)
        self.state_proj: nn.Linear | None = None
        if config.state_input == "token":  # one prefix token
            self.state_proj = nn.Linear(config.max_state_dim, width)
        elif config.state_input == "expert":  # added to every action token
            self.state_proj = nn.Linear(config.max_state_dim, expert_width)
        self.pose_normalizer: Normalizer | None = None  # the auxiliary loss's target
        self.pose_head: nn.Linear | None = None
        if config.pose_auxiliary_weight > 0:
            self.pose_normalizer = Normalizer(keys.ENVIRONMENT_STATE, stats, mode)
            features = width  # "output": the state token's last-layer output
            if config.pose_auxiliary_source == "values":
                features = config.language.num_kv_heads * config.language.head_dim
            self.pose_head = nn.Linear(features, self.pose_normalizer.dim)

        tac = config.tactile
        self.contact_detector = ContactDetector(tac.contact_rule)
        self.tactile_encoder: TactileEncoder | None = None
        self.gate: ContactGate | None = None
        if config.tactile_mode != "none":
            self.tactile_normalizer = Normalizer(keys.TACTILE, stats, mode, reduce=True)
            self.tactile_encoder = TactileEncoder(
                width, tac.num_tokens, tac.token_grid, tac.hidden_dim, tac.token_dim
            )
            self.gate = ContactGate(config.tactile_mode)
        self._tokenizer: PromptTokenizer | None = None

    @property
    def tokenizer(self) -> PromptTokenizer:
        """The config's prompt tokenizer, built on first use (it may read files)."""
        if self._tokenizer is None:
            tokenizer = make_tokenizer(self.config.tokenizer)
            if tokenizer.vocab_size > self.config.vocab_size:
                raise ValueError(
                    f"tokenizer {self.config.tokenizer!r} has {tokenizer.vocab_size} tokens, "
                    f"more than the config's vocab_size {self.config.vocab_size}"
                )
            self._tokenizer = tokenizer
        return self._tokenizer

    @property
    def device(self) -> torch.device:
        return self.action_in_proj.weight.device

    def make_observation(
        self, batch: Mapping[str, Any], contact: torch.Tensor | None = None
    ) -> Observation:
        """Raw batch -> validated `Observation` (resize, normalize, tokenize)."""
        return make_observation(
            batch,
            self.config,
            self.tokenizer,
            self.state_normalizer,
            contact,
            self.environment_normalizer,
        )

    # --- embedding -------------------------------------------------------------------------

    def detect_contact(self, observation: Observation) -> tuple[torch.Tensor, torch.Tensor]:
        """(contact (B,) bool, activity (B,)); a caller-supplied flag overrides the detector."""
        contact, activity = self.contact_detector(observation.tactile)
        return (contact if observation.contact is None else observation.contact), activity

    def embed_prefix(self, observation: Observation, drop_closed_tactile: bool = False) -> Prefix:
        """Images, prompt and (gated) tactile tokens of `observation`."""
        model = self.paligemma_with_expert.paligemma.model
        dtype = self.action_in_proj.weight.dtype  # inputs enter the network in its dtype
        tokens, attendable, structural = [], [], []
        # The tower sees every camera's image in one batch (per-image math: it only saves
        # the per-call overhead, which dominates at small widths).
        towered = [c for c in self.config.cameras if c not in observation.image_features]
        embedded = {}
        if towered:
            pixels = torch.cat([observation.images[c] for c in towered]).to(dtype)
            parts = model.embed_image(pixels).split(observation.batch_size)  # (B, N, D) each
            embedded = dict(zip(towered, parts, strict=True))
        for cam in self.config.cameras:
            if cam in observation.image_features:  # cached cells of the frozen tower
                image_tokens = model.embed_image_features(observation.image_features[cam])
            else:
                image_tokens = embedded[cam]  # (B, N, D)
            valid = observation.image_masks[cam][:, None].expand(-1, image_tokens.shape[1])
            tokens.append(image_tokens)
            attendable.append(valid)
            structural.append(valid)
        # Padding columns no sample uses are dropped: they are masked and do not advance
        # the positions, so this is exact, and it keeps short prompts cheap.
        used_columns = observation.prompt_mask.any(dim=0).nonzero()
        used = int(used_columns.max()) + 1 if len(used_columns) else 0
        prompt_mask = observation.prompt_mask[:, :used]  # (B, L')
        tokens.append(model.language_model.embed(observation.prompt_tokens[:, :used]))
        attendable.append(prompt_mask)
        structural.append(prompt_mask)
        state_token_index = None
        if self.config.state_input == "token":
            assert self.state_proj is not None
            state_token_index = sum(part.shape[1] for part in tokens)
            tokens.append(self.state_proj(observation.state.to(dtype))[:, None])  # (B, 1, D)
            state_valid = torch.ones_like(prompt_mask[:, :1])
            attendable.append(state_valid)
            structural.append(state_valid)

        contact, activity = self.detect_contact(observation)
        skipped, key_bias = 0, None
        gate = torch.zeros(observation.batch_size, device=self.device)
        if self.tactile_encoder is not None and self.gate is not None:
            raw = observation.tactile  # (B, 15, 8) raw counts: the gate reads absolute force
            tactile = self.tactile_normalizer.normalize(raw)  # (B, 15, 8)
            gate_open = self.gate.is_open(contact)
            if drop_closed_tactile and not bool(gate_open.any()):
                skipped = self.config.tactile.num_tokens  # slots kept for the positions only
            else:
                gated = self.gate(self.tactile_encoder(tactile.to(dtype)), contact, raw, activity)
                tokens.append(gated.tokens)  # (B, 36, D)
                attendable.append(gated.attendable)
                # Structurally always present: positions come from padding, never contact.
                structural.append(torch.ones_like(gated.attendable))
                gate = gated.weight
                if gated.key_bias is not None:  # zero bias on every non-tactile key
                    others = sum(part.shape[1] for part in attendable[:-1])
                    key_bias = F.pad(gated.key_bias, (others, 0))  # (B, P)
        structural_mask = torch.cat(structural, dim=1)  # (B, P)
        return Prefix(
            tokens=torch.cat(tokens, dim=1),
            attendable=torch.cat(attendable, dim=1),
            positions=positions_from_valid(structural_mask),
            next_position=structural_mask.sum(dim=1) + skipped,
            contact=contact,
            activity=activity,
            gate=gate,
            key_bias=key_bias,
            state=observation.state if self.config.state_input == "expert" else None,
            state_token_index=state_token_index,
        )

    def embed_suffix(
        self, noisy_actions: torch.Tensor, time: torch.Tensor, state: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, H, A) noisy actions, (B,) time -> action tokens (B, H, De), adaRMS cond (B, De);
        `state` (B, S) is added to every action token (`state_input="expert"`)."""
        dtype = self.action_in_proj.weight.dtype  # float32 actions enter bf16 weights too
        time_emb = sincos_time_embedding(time, self.config.expert.width).to(dtype)
        cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(time_emb))))
        tokens = self.action_in_proj(noisy_actions.to(dtype))  # (B, H, De)
        if state is not None:
            assert self.state_proj is not None
            tokens = tokens + self.state_proj(state.to(dtype))[:, None]
        return tokens, cond

    def _suffix_layout(self, prefix: Prefix) -> tuple[torch.Tensor, torch.Tensor]:
        """(mask (B, H, P + H), positions (B, H)) of the action tokens."""
        batch, horizon = prefix.tokens.shape[0], self.config.action_horizon
        device = prefix.attendable.device
        ar = torch.zeros(batch, prefix.tokens.shape[1] + horizon, dtype=torch.long, device=device)
        ar[:, prefix.tokens.shape[1]] = 1  # the action block starts a new causal segment
        attendable = F.pad(prefix.attendable, (0, horizon), value=True)
        mask = attention_mask(ar, attendable)[:, -horizon:]
        steps = torch.arange(horizon, device=prefix.positions.device)
        return mask, prefix.next_position[:, None] + steps

    def predict_velocity(
        self,
        prefix: Prefix,
        noisy_actions: torch.Tensor,
        time: torch.Tensor,
        kv_cache: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> torch.Tensor:
        """(B, H, A) velocity field; recomputes the prefix unless `kv_cache` holds it."""
        return self._forward(prefix, noisy_actions, time, kv_cache)[0]

    def _forward(
        self,
        prefix: Prefix,
        noisy_actions: torch.Tensor,
        time: torch.Tensor,
        kv_cache: list[tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(velocity (B, H, A), the state token's features the pose head reads (B, F), or
        None without a pose head or when `kv_cache` holds the prefix)."""
        suffix_tokens, cond = self.embed_suffix(noisy_actions, time, prefix.state)
        suffix_mask, suffix_positions = self._suffix_layout(prefix)
        key_bias = prefix.padded_key_bias(suffix_tokens.shape[1])  # (B, P + H) or None
        pose_features = None
        if kv_cache is not None:
            _, out, _ = self.paligemma_with_expert(
                None, suffix_tokens, suffix_mask, suffix_positions, cond, kv_cache, key_bias
            )
        else:
            prefix_mask = attention_mask(torch.zeros_like(prefix.positions), prefix.attendable)
            prefix_mask = F.pad(prefix_mask, (0, suffix_tokens.shape[1]), value=False)
            mask = torch.cat([prefix_mask, suffix_mask], dim=1)  # (B, P + H, P + H)
            positions = torch.cat([prefix.positions, suffix_positions], dim=1)
            # Only the pose head (reading the state token's output) needs the prefix output.
            reads_prefix = (
                self.pose_head is not None and self.config.pose_auxiliary_source != "values"
            )
            prefix_out, out, layers_kv = self.paligemma_with_expert(
                prefix.tokens,
                suffix_tokens,
                mask,
                positions,
                cond,
                key_bias=key_bias,
                prefix_output=reads_prefix,
            )
            if self.pose_head is not None:
                pose_features = self._pose_features(prefix, prefix_out, layers_kv)
        assert out is not None
        return self.action_out_proj(out), pose_features

    def _pose_features(
        self,
        prefix: Prefix,
        prefix_out: torch.Tensor | None,
        layers_kv: list[tuple[torch.Tensor, torch.Tensor]],
    ) -> torch.Tensor:
        """(B, F): what the pose head reads of the state token (`pose_auxiliary_source`)."""
        index = prefix.state_token_index
        assert index is not None
        if self.config.pose_auxiliary_source == "values":  # what the action expert reads of it
            return layers_kv[-1][1][:, :, index].flatten(1)  # (B, KV * hd)
        assert prefix_out is not None
        return prefix_out[:, index]  # (B, D)

    def set_sampling_noise_scale(self, scale: float) -> None:
        """Sample from `scale` x N(0, I) from now on (`ModelConfig.sampling_noise_scale`);
        evaluation sets it to choose the sampler without retraining."""
        if self.config.objective != "flow":
            raise ValueError(
                f"an expert trained by {self.config.objective!r} does not sample from flow noise"
            )
        self.config = dataclasses.replace(self.config, sampling_noise_scale=scale)

    # --- training --------------------------------------------------------------------------

    @staticmethod
    def sample_flow_time(batch_size: int) -> torch.Tensor:
        """(B,) flow-matching times t ~ Beta(1.5, 1) * 0.999 + 0.001 (openpi: sample_time),
        from the global RNG; t = 1 is pure noise."""
        beta = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0))
        return beta.sample((batch_size,)) * 0.999 + 0.001

    def compute_loss(
        self,
        batch: Mapping[str, Any],
        noise: torch.Tensor | None = None,
        time: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Flow-matching MSE on a raw batch (normalized actions; padded dims excluded, and
        `keys.ACTION_IS_PAD` steps unless `config.loss_on_padded_steps`), plus
        `config.pose_auxiliary_weight` times the pose regression's MSE when it is on.
        `noise` (B, H, A_max) and `time` (B,) are drawn when None (zero noise at t = 1 for
        `config.objective` "regression"); fixing them gives a deterministic loss."""
        observation = self._noised_state(self.make_observation(batch))
        observation = self._blanked_cameras(self._shifted_tactile(observation))
        actions = as_tensor(batch, keys.ACTION, self.device).float()
        expected = (observation.batch_size, self.config.action_horizon, self.action_dim)
        if tuple(actions.shape) != expected:
            raise ValueError(
                f"{keys.ACTION}: expected shape {expected}, got {tuple(actions.shape)}"
            )
        check_finite(keys.ACTION, actions)
        valid_steps = torch.ones(expected[:2], dtype=torch.bool, device=self.device)
        if keys.ACTION_IS_PAD in batch and not self.config.loss_on_padded_steps:
            valid_steps = ~as_tensor(batch, keys.ACTION_IS_PAD, self.device).bool()
        actions = pad_last(self.action_normalizer.normalize(actions), self.config.max_action_dim)

        regression = self.config.objective == "regression"  # one point of the flow
        if noise is None:
            noise = torch.zeros_like(actions) if regression else torch.randn_like(actions)
        if time is None:
            batch_size = actions.shape[0]
            time = torch.ones(batch_size) if regression else self.sample_flow_time(batch_size)
        noise, time = noise.to(self.device), time.to(self.device)
        t = time[:, None, None]
        noisy = t * noise + (1 - t) * actions
        target = noise - actions
        prefix = self.embed_prefix(observation)
        velocity, pose_features = self._forward(prefix, noisy, time)

        dims = torch.arange(self.config.max_action_dim, device=self.device) < self.action_dim
        weight = (valid_steps[:, :, None] & dims).float()  # (B, H, A_max)
        loss = ((velocity - target) ** 2 * weight).sum() / weight.sum().clamp_min(1.0)
        if self.pose_head is not None:
            assert pose_features is not None
            loss = loss + self.config.pose_auxiliary_weight * self.pose_loss(batch, pose_features)
        return loss

    def _noised_state(self, observation: Observation) -> Observation:
        """`observation` with `config.state_noise_std` * N(0, I) added to the normalized
        proprioceptive state's real dims (training only; unchanged when it is 0)."""
        std = self.config.state_noise_std
        if std == 0:
            return observation
        dims = torch.arange(observation.state.shape[-1], device=self.device) < self.state_dim
        noise = std * torch.randn_like(observation.state) * dims
        return dataclasses.replace(observation, state=observation.state + noise)

    def _shifted_tactile(self, observation: Observation) -> Observation:
        """`observation` with each sample's (15, 8) pad image moved by a random whole number
        of rows in [-n, n], n = `config.tactile_shift_rows`, zero-filled (training only;
        unchanged when n is 0 or the model reads no touch)."""
        n = self.config.tactile_shift_rows
        if n == 0 or self.config.tactile_mode == "none":
            return observation
        tactile = observation.tactile  # (B, R, C)
        shift = torch.randint(-n, n + 1, (tactile.shape[0],), device=tactile.device)
        return dataclasses.replace(observation, tactile=shift_rows(tactile, shift))

    def _blanked_cameras(self, observation: Observation) -> Observation:
        """`observation` with each sample's frame from each camera replaced, with probability
        `config.camera_blank_prob` and independently per camera, by an all-black frame (-1 in
        [-1, 1]; for cached frozen-tower cells, the tower's cells of that frame). Training
        only; unchanged when the probability is 0."""
        p = self.config.camera_blank_prob
        if p == 0:
            return observation
        batch, device = observation.batch_size, self.device

        def blanked(frames: torch.Tensor, black: torch.Tensor) -> torch.Tensor:
            hit = torch.rand(batch, device=device) < p
            return torch.where(hit.view(-1, *[1] * (frames.dim() - 1)), black, frames)

        images = {
            cam: blanked(image, torch.full_like(image[:1], -1.0))
            for cam, image in observation.images.items()
        }
        features = {}
        if observation.image_features:
            tower = self.paligemma_with_expert.paligemma.model.vision_tower
            assert isinstance(tower, FrozenCNNTower)  # cached cells come from one (Observation)
            resolution = self.config.vision.image_size
            black = torch.full((1, 3, resolution, resolution), -1.0, device=device)
            black_cells = tower.features(black)  # (1, h, w, C)
            features = {
                cam: blanked(cells, black_cells.to(cells.dtype))
                for cam, cells in observation.image_features.items()
            }
        return dataclasses.replace(observation, images=images, image_features=features)

    def pose_loss(self, batch: Mapping[str, Any], state_token: torch.Tensor) -> torch.Tensor:
        """MSE of the normalized object pose regressed from the state token's features
        (B, F) (`config.pose_auxiliary_source`); the batch must hold
        `keys.ENVIRONMENT_STATE` (B, E)."""
        assert self.pose_head is not None and self.pose_normalizer is not None
        if keys.ENVIRONMENT_STATE not in batch:
            raise ValueError(
                f"pose_auxiliary_weight > 0 trains on {keys.ENVIRONMENT_STATE!r}, which the "
                "batch lacks: record the demonstrations with the object pose (tacvla collect)"
            )
        pose = as_tensor(batch, keys.ENVIRONMENT_STATE, self.device).float()
        expected = (state_token.shape[0], self.pose_normalizer.dim)
        if tuple(pose.shape) != expected:
            raise ValueError(
                f"{keys.ENVIRONMENT_STATE}: expected shape {expected}, got {tuple(pose.shape)}"
            )
        check_finite(keys.ENVIRONMENT_STATE, pose)
        predicted = self.pose_head(state_token.float())  # (B, E)
        return F.mse_loss(predicted, self.pose_normalizer.normalize(pose))

    # --- sampling --------------------------------------------------------------------------

    @torch.no_grad()
    def sample(
        self,
        observation: Observation,
        noise: torch.Tensor | None = None,
        num_steps: int | None = None,
        use_kv_cache: bool = True,
        drop_closed_tactile: bool = False,
        fast: bool = True,
        compiled: bool = False,
        action_prefix: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Sample:
        """Euler integration of the flow from t = 1 (noise) to t = 0 (actions).

        noise: (B, H, A_max) or None (`config.sampling_noise_scale` * N(0, I), drawn from
        `generator`, else from torch's global one; a "regression" expert takes one step from
        zero noise). The prefix
        runs once into a KV cache and each step runs only the suffix, with what the steps
        share computed once (`tacvla.model.sampler`). `fast=False` sends every step through
        `predict_velocity` instead, and `use_kv_cache=False` recomputes the prefix at every
        step: the straightforward paths, for tests and benchmarks. `compiled=True` runs the
        planned steps through `torch.compile` (`sampler.compiled_euler`; opt-in: its first
        chunk compiles for seconds). `action_prefix`: (B, K, A) actions in robot units, K < H,
        that the chunk must start with; the rest is denoised against them
        (`sampler.Inpainting`).
        """
        if compiled and not (use_kv_cache and fast):
            raise ValueError("compiled=True compiles the planned path: keep use_kv_cache and fast")
        steps = num_steps or self.config.num_sampling_steps
        scale = self.config.sampling_noise_scale
        if self.config.objective == "regression":  # the chunk is minus the velocity at t = 1
            steps, scale = 1, 0.0
        batch, horizon = observation.batch_size, self.config.action_horizon
        shape = (batch, horizon, self.config.max_action_dim)
        if noise is None:
            noise = scale * torch.randn(shape, device=self.device, generator=generator)
        elif tuple(noise.shape) != shape:
            raise ValueError(f"noise: expected shape {shape}, got {tuple(noise.shape)}")
        prefix = self.embed_prefix(observation, drop_closed_tactile)
        x = noise.to(self.device)
        inpainting = None if action_prefix is None else self._inpainting(action_prefix, x)
        if use_kv_cache and fast:
            x = denoise(self, prefix, x, steps, compiled, inpainting)
        else:
            kv_cache = fill_kv_cache(self, prefix) if use_kv_cache else None
            dt = -1.0 / steps
            for t in flow_times(steps):
                time = torch.full((batch,), t, device=self.device)
                x = x + dt * self.predict_velocity(prefix, x, time, kv_cache)
                if inpainting is not None:
                    x = inpainting.apply(x, t + dt)
        actions = self.action_normalizer.unnormalize(x[..., : self.action_dim])
        return Sample(
            actions=actions, contact=prefix.contact, activity=prefix.activity, gate=prefix.gate
        )

    def _inpainting(self, action_prefix: torch.Tensor, noise: torch.Tensor) -> Inpainting:
        """`Inpainting` of (B, K, A) robot-unit actions, given the (B, H, A_max) noise."""
        batch, horizon, _ = noise.shape
        shape = tuple(action_prefix.shape)
        if len(shape) != 3 or shape[0] != batch or shape[2] != self.action_dim:
            raise ValueError(
                f"action_prefix: expected shape ({batch}, K, {self.action_dim}), got {shape}"
            )
        if not 0 < shape[1] < horizon:
            raise ValueError(
                f"action_prefix: K = {shape[1]} actions; expected 0 < K < the horizon {horizon}"
            )
        target = self.action_normalizer.normalize(action_prefix.to(self.device).float())
        target = pad_last(target, self.config.max_action_dim)
        return Inpainting(target=target, noise=noise[:, : shape[1]].float())

    def sample_actions(
        self,
        batch: Mapping[str, Any],
        noise: torch.Tensor | None = None,
        num_steps: int | None = None,
    ) -> torch.Tensor:
        """(B, H, A) un-normalized action chunks for a raw batch."""
        return self.sample(self.make_observation(batch), noise, num_steps).actions
