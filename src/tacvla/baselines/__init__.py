"""The paper's diffusion baselines, both conditioned on the same tactile input as TacVLA:
Diffusion Policy + tactile (`build_diffusion_policy`) and DP3 + tactile (`build_dp3`).

Both are `tacvla.interface.PolicyModel`s taking raw batches with n_obs_steps = 2 and a
16-step chunk; `DiffusionChunkPolicy` serves either as a `ChunkPolicy`.
"""

from tacvla.baselines.chunk_policy import DiffusionChunkPolicy
from tacvla.baselines.diffusion_policy import CONFIGS as DP_CONFIGS
from tacvla.baselines.diffusion_policy import DiffusionPolicyConfig, build_diffusion_policy
from tacvla.baselines.dp3 import CONFIGS as DP3_CONFIGS
from tacvla.baselines.dp3 import DP3Config, build_dp3
from tacvla.baselines.policy import DiffusionBaseline
from tacvla.baselines.saving import load_baseline, save_baseline

__all__ = [
    "DP3_CONFIGS",
    "DP_CONFIGS",
    "DP3Config",
    "DiffusionBaseline",
    "DiffusionChunkPolicy",
    "DiffusionPolicyConfig",
    "build_diffusion_policy",
    "build_dp3",
    "load_baseline",
    "save_baseline",
]
