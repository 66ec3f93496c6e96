"""The TacVLA model: a pi0.5-style VLA with contact-gated tactile tokens (paper, section III).

Modules: `observation` (the data contract), `configs` (named configs), `tactile` (tokenizer
and contact detector), `gate`, `backbone` (SigLIP + Gemma), `expert` (adaRMS action expert),
`attention` / `transformer` (joint attention, KV cache), `policy` (loss and sampling),
`preprocess` (raw batch -> Observation), `normalize`, `build` (build / save / load),
`inference` (the ChunkPolicy), `bench` (latency).
"""

from tacvla.model.build import build_policy_model, load_pretrained, save_pretrained
from tacvla.model.configs import CONFIGS, ModelConfig, get_config
from tacvla.model.observation import Observation
from tacvla.model.policy import TacVLAPolicyModel

__all__ = [
    "CONFIGS",
    "ModelConfig",
    "Observation",
    "TacVLAPolicyModel",
    "build_policy_model",
    "get_config",
    "load_pretrained",
    "save_pretrained",
]
