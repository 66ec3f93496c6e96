"""Named TacVLA model configurations (frozen dataclasses) and what follows from them.

A config fixes every dimension of the model; everything else is derived from it: the
tokenizer kind, the RoPE base of every layer, which modules LoRA wraps and which train fully,
and a reduced-width copy for tests (`ModelConfig.reduced()`). Registry: `CONFIGS`, looked up
by `get_config(name)`.

- `tiny`: trains on two CPU cores in minutes (64 px images, patch 16, width 128, 2 layers).
- `tiny-effnet`: `tiny` with an ImageNet-pretrained, frozen EfficientNet-Lite0 as its vision
  tower (96 px, stride 16); its features are cached once per recorded frame.
- `gemma3-270m`: the language backbone has Gemma 3 270M's dimensions (real weights load from
  the PyPI GGUF package); SigLIP vision and the action expert start from scratch.
- `pi05`: pi0.5's full dimensions (SigLIP So400m/14 at 224 px, Gemma 2B, Gemma 300M expert),
  the layout of `lerobot/pi05_base`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

from tacvla import keys
from tacvla.config_fields import NON_NEGATIVE
from tacvla.contact_rule import VITAC_PAD, ContactRule

TactileMode = Literal["gated", "ungated", "graded", "none"]
GemmaFamily = Literal["gemma", "gemma3"]
TokenizerKind = Literal["ascii", "paligemma", "gemma3"]
NormalizationMode = Literal["quantile", "zscore"]
StateInput = Literal["prompt", "token", "expert"]
Objective = Literal["flow", "regression"]
PoseSource = Literal["output", "values"]
VisionEncoder = Literal["siglip", "efficientnet_lite0"]

# The projections LoRA wraps in both transformers (REFERENCE section 2).
LORA_PROJECTIONS: tuple[str, ...] = (
    "q_proj",
    "k_proj",
    "v_proj",
    "o_proj",
    "gate_proj",
    "up_proj",
    "down_proj",
)
BACKBONE_PREFIX = "paligemma_with_expert.paligemma.model"
LANGUAGE_PREFIX = f"{BACKBONE_PREFIX}.language_model"
VISION_PREFIXES = (f"{BACKBONE_PREFIX}.vision_tower", f"{BACKBONE_PREFIX}.multi_modal_projector")
EXPERT_PREFIX = "paligemma_with_expert.gemma_expert.model"
HEAD_MODULES = ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out")
TACTILE_PREFIX = "tactile_encoder"
POSE_HEAD = "pose_head"  # the auxiliary pose regressor (pose_auxiliary_weight > 0)
STATE_PROJECTION = "state_proj"  # the state's projection (state_input "token" / "expert")
GATE_PREFIX = "gate"  # the contact gate; it has parameters in mode "graded" only
CNN_STRIDE, CNN_CHANNELS = 16, 112  # EfficientNet-Lite0's stride-16 map


@dataclass(frozen=True)
class VisionConfig:
    """The vision tower. Tokens per image = (image_size // patch_size) ** 2.

    `encoder="siglip"`: SigLIP (pi0.5's), trained or loaded with the rest. For
    `"efficientnet_lite0"` the tower is ImageNet-pretrained EfficientNet-Lite0, frozen, read at
    its stride-16 map (`patch_size` must be 16, `width` its 112 channels; depth, MLP and heads
    are unused), plus a learned position embedding per cell; its features can be computed
    once per recorded frame (`tacvla.data.features`), so training never runs it.
    """

    width: int
    depth: int = field(metadata=NON_NEGATIVE)  # 0 for the frozen CNN (no SigLIP layers)
    mlp_dim: int = field(metadata=NON_NEGATIVE)
    num_heads: int
    image_size: int
    patch_size: int
    encoder: VisionEncoder = "siglip"

    @property
    def tokens_per_image(self) -> int:
        return (self.image_size // self.patch_size) ** 2


# The frozen ImageNet EfficientNet-Lite0 on the simulator's 96 px frames (6 x 6 cells per
# camera): `tiny-effnet`'s tower, and the Diffusion Policy baseline's pretrained encoder
# (`dp_effnet`), so both read the same cached cells.
EFFICIENTNET_VISION = VisionConfig(
    width=CNN_CHANNELS,
    depth=0,
    mlp_dim=0,
    num_heads=1,
    image_size=96,
    patch_size=CNN_STRIDE,
    encoder="efficientnet_lite0",
)


@dataclass(frozen=True)
class GemmaConfig:
    """One Gemma-style transformer (the language backbone or the action expert).

    Both transformers share attention in every layer, so the expert must match the backbone in
    depth, head count, KV head count and head_dim; only width and MLP size differ.
    """

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    family: GemmaFamily = "gemma"
    rms_norm_eps: float = 1e-6
    # Gemma 3 alternates 5 sliding-window (local) layers with 1 global layer, each with its own
    # RoPE base. The prefix is shorter than the 512-token window, so only the base differs.
    sliding_window_pattern: int = 6
    rope_theta: float = 10_000.0
    global_rope_theta: float = 1_000_000.0

    def layer_rope_thetas(self) -> tuple[float, ...]:
        """RoPE max wavelength of each layer."""
        if self.family == "gemma":
            return (self.rope_theta,) * self.depth
        pattern = self.sliding_window_pattern
        return tuple(
            self.global_rope_theta if (i + 1) % pattern == 0 else self.rope_theta
            for i in range(self.depth)
        )


@dataclass(frozen=True)
class TactileConfig:
    """Tactile tokenizer and contact detector (paper section III-B)."""

    num_tokens: int = 36  # laid out on a token_grid for the 2D sin-cos positional embedding
    token_grid: tuple[int, int] = (6, 6)
    hidden_dim: int = 256  # MLP width of the tactile tokenizer
    token_dim: int = 64  # per-token width before the projection to the backbone width
    # The contact rule (`tacvla.contact_rule`): more than `contact_min_count` taxels above
    # `contact_threshold`. Training sets both from its datasets' recorded pad rule
    # (`tacvla.train`); these defaults, the real 3D-ViTac-style pad's, apply to datasets that
    # record none and to models built outside training.
    contact_threshold: float = VITAC_PAD.threshold
    contact_min_count: int = field(default=VITAC_PAD.min_count, metadata=NON_NEGATIVE)

    @property
    def contact_rule(self) -> ContactRule:
        return ContactRule(self.contact_threshold, self.contact_min_count)


@dataclass(frozen=True)
class ModelConfig:
    """Every dimension of a TacVLA model."""

    name: str
    vision: VisionConfig
    language: GemmaConfig
    expert: GemmaConfig
    vocab_size: int
    tokenizer: TokenizerKind
    max_prompt_len: int
    tactile: TactileConfig = field(default_factory=TactileConfig)
    tactile_mode: TactileMode = "gated"
    cameras: tuple[str, ...] = keys.CAMERAS
    action_horizon: int = 10
    max_action_dim: int = 32
    max_state_dim: int = 32
    num_sampling_steps: int = 10
    # The flow's starting noise is `sampling_noise_scale * N(0, I)` when no noise is given:
    # 1 is pi0.5's sampler; 0 makes sampling deterministic. Beyond the paper: on the
    # simulated T1 a model trained on multimodal demonstrations succeeded far more often
    # from zero noise (results/diagnosis/). Choose it on validation seeds, per task.
    sampling_noise_scale: float = field(default=1.0, metadata=NON_NEGATIVE)
    # How the action expert is trained. "flow" is pi0.5's flow matching. "regression"
    # (beyond the paper, a diagnostic) trains the same network at one point of the flow, a
    # zero chunk at t = 1, whose velocity is then minus the chunk: the MSE regression of it,
    # sampled in one Euler step from zero noise (`num_sampling_steps` and
    # `sampling_noise_scale` unused). On T3 given the object's pose, DP3's U-Net learned
    # the chunk faster this way than by flow matching (results/diagnosis/).
    objective: Objective = "flow"
    # Chunk steps past an episode's end (`keys.ACTION_IS_PAD`, holding the repeated last
    # action) are left out of the flow-matching loss: they are not demonstrated. True gives
    # LeRobot's pi0.5 loss instead, the mean over every step (padded ones included).
    loss_on_padded_steps: bool = False
    normalization: NormalizationMode = "quantile"
    # How the state enters the prefix. "prompt" is pi0.5's: the normalized state as 256-bin
    # integers written into the prompt, which pi05_base reads through its pretrained
    # tokenizer and language model. "token": one prefix token after the prompt, a learned
    # projection of the normalized, padded state (pi0's `state_proj`, moved from the suffix
    # into the prefix so the KV cache holds it); the prompt is then the instruction alone.
    # "expert": a learned projection of the state is added to every action token's input
    # (the action expert reads it directly, as pi0's suffix state token lets it); the prompt
    # is the instruction alone. A model trained from scratch on one character per token must
    # first learn to read numbers from digit strings; results/diagnosis/ measures the options.
    state_input: StateInput = "prompt"
    # Diagnostic only (results/diagnosis/): the simulator's privileged object pose
    # (`keys.ENVIRONMENT_STATE`) is appended to the state, which isolates perception from
    # control. No benchmarked method uses it.
    privileged_state: bool = False
    # Beyond the paper (results/diagnosis/): the weight of an auxiliary loss, the MSE of the
    # normalized object pose (`keys.ENVIRONMENT_STATE`) regressed from the state token
    # (`pose_head`, reading `pose_auxiliary_source`). Training only: the pose comes from the
    # recorded demonstrations and is never read at inference, so the policy still acts from
    # pixels, state and touch. Measured: the tower then reads the object's position to a few
    # mm, yet success did not rise. Needs `state_input="token"`; 0 turns it off.
    pose_auxiliary_weight: float = field(default=0.0, metadata=NON_NEGATIVE)
    # What the pose head reads of the state token: "output", its last-layer output, which
    # the action expert never reads; "values", its last-layer attention values, which the
    # expert reads directly (so the pose must already be in the state token one layer
    # earlier).
    pose_auxiliary_source: PoseSource = "output"
    # Beyond the paper (results/diagnosis/): training-only Gaussian noise of this standard
    # deviation on the normalized proprioceptive state (its real dims; the privileged pose
    # of diagnostic models is never noised). Against a shortcut the diagnosis measured: in
    # demonstrations the arm's position predicts the object's (the expert always approaches
    # it), so a policy can read where the object is from its own state, which fails once
    # its rollouts leave the demonstrations' states. Noise makes the state a worse witness
    # of position than the cameras. Needs state_input "token" or "expert" (the prompt's
    # digits are written before it); 0 turns it off. Inference never adds noise.
    state_noise_std: float = field(default=0.0, metadata=NON_NEGATIVE)
    # Beyond the paper (results/diagnosis/trace_press_clip.md): training-only translation of
    # each sample's pad image by a random whole number of taxel rows in [-n, n], zero-filled
    # (rows run along the finger). Against a cue the trace measured: the scripted experts
    # always grasp at the object's centre, so in demonstrations the object touches the same
    # rows in every phase, and the policy learns that place as part of what it does next; a
    # grasp 5 mm lower moves the contact 2 rows and the T2 model then never carries the
    # freed clip to the bowl. 0 turns it off. Inference never shifts.
    tactile_shift_rows: int = field(default=0, metadata=NON_NEGATIVE)
    # Beyond the paper: training-only camera dropout. Each training sample's frame from each
    # camera is replaced, with this probability and independently per camera, by an
    # all-black frame, what a blocked camera sends. Against what the benchmark measured: no
    # demonstration shows a blocked camera, and with the front camera blocked every TacVLA
    # variant fell to 2 of 20 on T4 (`results/full_lossless/`; TacVLA from 15), the wrist
    # camera and the pad unused. In [0, 1); 0 turns it off. Inference never blanks.
    camera_blank_prob: float = field(default=0.0, metadata=NON_NEGATIVE)
    # Which parts start from pretrained weights (`weights.load_pretrained_weights`). LoRA
    # adapts only pretrained transformers; whatever starts from scratch trains fully.
    vision_pretrained: bool = False
    language_pretrained: bool = False
    expert_pretrained: bool = False

    def __post_init__(self) -> None:
        if not self.camera_blank_prob < 1:
            raise ValueError(
                f"config {self.name!r}: camera_blank_prob must lie in [0, 1), got "
                f"{self.camera_blank_prob}"
            )
        lm, ex = self.language, self.expert
        shared = ("depth", "num_heads", "num_kv_heads", "head_dim")
        mismatched = [f for f in shared if getattr(lm, f) != getattr(ex, f)]
        if mismatched:
            raise ValueError(
                f"config {self.name!r}: the action expert shares attention with the backbone, so "
                f"{mismatched} must match; got language {[getattr(lm, f) for f in mismatched]} "
                f"vs expert {[getattr(ex, f) for f in mismatched]}"
            )
        if self.vision.encoder == "efficientnet_lite0" and (
            self.vision.patch_size,
            self.vision.width,
        ) != (CNN_STRIDE, CNN_CHANNELS):
            raise ValueError(
                f"config {self.name!r}: the efficientnet_lite0 tower is read at stride "
                f"{CNN_STRIDE} with {CNN_CHANNELS} channels: set vision.patch_size="
                f"{CNN_STRIDE} and vision.width={CNN_CHANNELS}"
            )
        if self.pose_auxiliary_weight > 0 and self.state_input != "token":
            raise ValueError(
                f"config {self.name!r}: pose_auxiliary_weight reads the state token's output; "
                f"set state_input='token' (got {self.state_input!r})"
            )
        if self.state_noise_std > 0 and self.state_input == "prompt":
            raise ValueError(
                f"config {self.name!r}: state_noise_std noises the projected state; set "
                "state_input='token' or 'expert' (the prompt's digits are written before it)"
            )
        rows, cols = self.tactile.token_grid
        if rows * cols != self.tactile.num_tokens:
            raise ValueError(
                f"tactile.token_grid {self.tactile.token_grid} must hold num_tokens="
                f"{self.tactile.num_tokens} tokens"
            )

    @property
    def num_tactile_tokens(self) -> int:
        """Tactile tokens in the prefix: 0 in mode "none" (plain pi0.5)."""
        return 0 if self.tactile_mode == "none" else self.tactile.num_tokens

    @property
    def prefix_len(self) -> int:
        """Prefix tokens: images, then prompt, then tactile."""
        images = len(self.cameras) * self.vision.tokens_per_image
        state = 1 if self.state_input == "token" else 0
        return images + self.max_prompt_len + state + self.num_tactile_tokens

    @property
    def lora_target_modules(self) -> dict[str, tuple[int, tuple[str, ...]]]:
        """Module-name prefix -> (LoRA rank = alpha, projection names wrapped under it).

        pi0.5: rank 16 on the language backbone, rank 32 on the action expert; only for the
        transformers that start pretrained (LoRA on random frozen weights would learn only a
        low-rank correction to noise). Empty when nothing is pretrained (`tiny`).
        """
        targets: dict[str, tuple[int, tuple[str, ...]]] = {}
        if self.language_pretrained:
            targets[LANGUAGE_PREFIX] = (16, LORA_PROJECTIONS)
        if self.expert_pretrained:
            targets[EXPERT_PREFIX] = (32, LORA_PROJECTIONS)
        return targets

    @property
    def fully_trained_modules(self) -> tuple[str, ...]:
        """Module-name prefixes that train fully in a LoRA run: what pi05_base lacks (the
        tactile encoder, the graded gate's score, the state token's projection, and the
        action and time heads, which openpi's pi0.5 fine-tuning also trains fully) and every
        part that starts from scratch (vision tower and projector, language model, action
        expert). A pretrained expert's
        adaRMS dense layers stay frozen with the rest of it, as openpi's LoRA freeze filter
        does."""
        modules: tuple[str, ...] = (TACTILE_PREFIX, *HEAD_MODULES)
        if self.state_input != "prompt":
            modules += (STATE_PROJECTION,)
        if self.pose_auxiliary_weight > 0:
            modules += (POSE_HEAD,)
        if self.vision.encoder == "efficientnet_lite0":  # the CNN stays frozen
            modules += (f"{BACKBONE_PREFIX}.vision_tower.position_embedding", VISION_PREFIXES[1])
        elif not self.vision_pretrained:
            modules += VISION_PREFIXES
        if not self.language_pretrained:
            modules += (LANGUAGE_PREFIX,)
        if not self.expert_pretrained:
            modules += (EXPERT_PREFIX,)
        if self.tactile_mode == "graded":
            modules += (GATE_PREFIX,)
        return modules

    def replace(self, **changes: object) -> ModelConfig:
        """A copy with `changes` applied (e.g. `tactile_mode="none"`)."""
        return dataclasses.replace(self, **changes)  # type: ignore[arg-type]

    def reduced(self) -> ModelConfig:
        """The same architecture (family, token topology, grouped-query attention) at a width
        that builds in a unit test: 2 layers, small widths, 32 px images with 4 tokens each,
        the ascii tokenizer."""
        vision = dataclasses.replace(
            self.vision, width=32, depth=1, mlp_dim=64, num_heads=2, image_size=32, patch_size=16
        )
        if self.vision.encoder == "efficientnet_lite0":  # the pretrained CNN has one size
            vision = dataclasses.replace(self.vision, image_size=32)

        def shrink(g: GemmaConfig, width: int) -> GemmaConfig:
            heads = min(g.num_heads, 4)
            kv = 1 if g.num_kv_heads < g.num_heads else heads
            return dataclasses.replace(
                g,
                width=width,
                depth=2,
                mlp_dim=2 * width,
                num_heads=heads,
                num_kv_heads=kv,
                head_dim=16,
                sliding_window_pattern=2,
            )

        return self.replace(
            name=f"{self.name}-reduced",
            vision=vision,
            language=shrink(self.language, 64),
            expert=shrink(self.expert, 32),
            vocab_size=min(self.vocab_size, 512),
            tokenizer="ascii",  # needs no files; the real tokenizers have their own tests
            tactile=dataclasses.replace(self.tactile, hidden_dim=32, token_dim=16),
            max_prompt_len=256,  # ascii, as in `tiny`
            action_horizon=4,
        )


def _tiny() -> ModelConfig:
    return ModelConfig(
        name="tiny",
        vision=VisionConfig(
            width=128, depth=2, mlp_dim=256, num_heads=4, image_size=64, patch_size=16
        ),
        language=GemmaConfig(
            width=128, depth=2, mlp_dim=384, num_heads=4, num_kv_heads=1, head_dim=32
        ),
        expert=GemmaConfig(
            width=64, depth=2, mlp_dim=192, num_heads=4, num_kv_heads=1, head_dim=32
        ),
        vocab_size=259,  # the ascii tokenizer: PAD, BOS, EOS + 256 bytes
        tokenizer="ascii",
        # One token per character: the longest task prompt with a 32-dim state of 3-digit bins
        # is 253 tokens. Padding columns no batch uses are dropped, so the budget costs nothing.
        max_prompt_len=256,
        tactile=TactileConfig(hidden_dim=128, token_dim=32),
        action_horizon=10,
        max_action_dim=16,
    )


def _tiny_effnet() -> ModelConfig:
    # `tiny` with a pretrained, frozen EfficientNet-Lite0 reading the 96 px frames the
    # simulator records, features cached once per frame.
    return _tiny().replace(name="tiny-effnet", vision=EFFICIENTNET_VISION)


def _gemma3_270m() -> ModelConfig:
    # Gemma 3 270M text dims (hidden 640, 18 layers, 4 heads, 1 KV head, head_dim 256).
    language = GemmaConfig(
        width=640,
        depth=18,
        mlp_dim=2048,
        num_heads=4,
        num_kv_heads=1,
        head_dim=256,
        family="gemma3",
    )
    return ModelConfig(
        name="gemma3-270m",
        vision=VisionConfig(
            width=384, depth=6, mlp_dim=1536, num_heads=6, image_size=112, patch_size=14
        ),
        language=language,
        expert=GemmaConfig(
            width=320, depth=18, mlp_dim=1024, num_heads=4, num_kv_heads=1, head_dim=256
        ),
        vocab_size=262_144,
        tokenizer="gemma3",
        # Gemma 3 spells numbers digit by digit (up to 4 tokens per state dim with the space):
        # the longest task prompt with a 32-dim state is 160 tokens.
        max_prompt_len=192,
        action_horizon=10,
        language_pretrained=True,
    )


def _pi05() -> ModelConfig:
    return ModelConfig(
        name="pi05",
        vision=VisionConfig(
            width=1152, depth=27, mlp_dim=4304, num_heads=16, image_size=224, patch_size=14
        ),
        language=GemmaConfig(
            width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256
        ),
        expert=GemmaConfig(
            width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256
        ),
        vocab_size=257_152,
        tokenizer="paligemma",
        max_prompt_len=200,
        action_horizon=10,
        vision_pretrained=True,
        language_pretrained=True,
        expert_pretrained=True,
    )


CONFIGS: dict[str, ModelConfig] = {
    c.name: c for c in (_tiny(), _tiny_effnet(), _gemma3_270m(), _pi05())
}


def get_config(name: str) -> ModelConfig:
    """The registered config `name` (one of `CONFIGS`)."""
    if name not in CONFIGS:
        raise ValueError(f"unknown model config {name!r}; expected one of {sorted(CONFIGS)}")
    return CONFIGS[name]
