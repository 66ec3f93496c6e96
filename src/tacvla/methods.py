"""The registry of methods the benchmark compares: TacVLA, its two ablations and the two
baselines, each a named entry rather than a copied script.

A `Method` says how to build the trainable `PolicyModel` from a named model config and
normalization statistics, how to save and load it, and how to wrap it as a `ChunkPolicy` for
evaluation. What samples its data loader must produce (`DataSpec`) and how many actions of a
chunk run before re-planning are read from the model config (`Chunking`), never restated.
TacVLA's ablations differ only in `tactile_mode`; the baselines differ only in their builder.
Model packages are imported when a method is used, so importing this registry never pulls
transformers or diffusers.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import torch

from tacvla import keys
from tacvla.checkpoint import CheckpointError, add_file, read_json
from tacvla.interface import ChunkPolicy, PolicyModel

METHOD_FILE = "method.json"  # written beside an exported policy so `tacvla eval` can load it
POSITION_STEPS_KEY = "position_steps"  # in METHOD_FILE: where the policy's position steps start


@dataclass(frozen=True)
class Chunking:
    """How a model config cuts time: frames of history in, a chunk of H actions out, the
    first `execute_steps` of them run open-loop before re-planning."""

    n_obs_steps: int  # 1 for TacVLA, 2 for the baselines
    action_horizon: int  # H
    execute_steps: int


@dataclass(frozen=True)
class DataSpec:
    """What one training sample must hold for a method."""

    n_obs_steps: int  # frames of observation history
    action_horizon: int  # H, the chunk length the model predicts
    point_cloud: bool = False  # DP3 reads `keys.POINT_CLOUD`
    # Diagnostic methods read the simulator's privileged `keys.ENVIRONMENT_STATE`.
    environment_state: bool = False
    # The cameras whose frames a sample holds: none for a method that reads no image (DP3,
    # the privileged MLP), so its loader decodes no video.
    cameras: tuple[str, ...] = keys.CAMERAS


@dataclass(frozen=True)
class OptimizerDefaults:
    """The optimizer each family was published with (REFERENCE sections 2 and 5)."""

    lr: float
    betas: tuple[float, float]
    weight_decay: float
    ema_decay: float | None  # None: no EMA of the weights
    # None: a fixed decay. Else the warm-up power of Diffusion Policy's EMA, whose decay
    # grows as 1 - (1 + step) ** -power up to `ema_decay` (`tacvla.train.state.WeightEMA`).
    ema_power: float | None = None


Builder = Callable[[str, Mapping[str, Any], Mapping[str, Any]], PolicyModel]


@dataclass(frozen=True)
class Method:
    """One comparable method. `build(config_name, stats, overrides)` returns a fresh model."""

    name: str
    label: str  # the name tables and figures print
    description: str
    default_config: str
    optimizer: OptimizerDefaults
    build: Builder
    save: Callable[[PolicyModel, Path], Any]
    load: Callable[[Path], PolicyModel]
    wrap: Callable[[PolicyModel], ChunkPolicy]
    # (config name, overrides) -> the model config `build` makes; a built model has it as
    # `.config`, and `chunking` reads its history, horizon and executed steps from it.
    resolve_config: Callable[[str, Mapping[str, Any]], Any]
    chunking: Callable[[Any], Chunking]
    point_cloud: bool = False  # the data spec's flags: inputs beyond the model config's
    environment_state: bool = False  # read at inference too (diagnostic methods)
    reads_images: bool = True  # False: training and the open-loop fit decode no camera
    # model config -> whether training alone reads `keys.ENVIRONMENT_STATE` (TacVLA's
    # auxiliary pose loss); evaluation never gives it. None: never.
    trains_on_pose: Callable[[Any], bool] | None = None
    supports_lora: bool = False
    # The model config has the `tactile.contact_*` fields: training sets them from the
    # datasets' recorded pad rule (`tacvla.train.with_datasets_contact_rule`).
    gates_on_contact: bool = True
    fixed_overrides: Mapping[str, Any] = field(default_factory=dict)
    # model config -> what the data loader caches per frame in place of images (a frozen
    # vision tower's cells), or None; None here: the method always reads images.
    frame_encoder: Callable[[Any], Any] | None = None

    def model_config(
        self, config_name: str | None = None, overrides: Mapping[str, Any] | None = None
    ) -> Any:
        """The model config `build_model(stats, config_name, overrides)` builds."""
        return self.resolve_config(config_name or self.default_config, self._merged(overrides))

    def data_spec(self, model_config: Any) -> DataSpec:
        """What a training sample must hold for a model of `model_config`."""
        chunking = self.chunking(model_config)
        pose = self.environment_state or bool(
            self.trains_on_pose and self.trains_on_pose(model_config)
        )
        cameras = keys.CAMERAS if self.reads_images else ()
        return DataSpec(
            chunking.n_obs_steps, chunking.action_horizon, self.point_cloud, pose, cameras
        )

    def execute_steps(self, model_config: Any) -> int:
        """k of the H predicted actions a rollout runs open-loop before re-planning."""
        return self.chunking(model_config).execute_steps

    def data_frame_encoder(self, model_config: Any) -> Any:
        """The `tacvla.data.features.FrameEncoder` of `model_config`, or None."""
        return None if self.frame_encoder is None else self.frame_encoder(model_config)

    def build_model(
        self,
        stats: Mapping[str, Any],
        config_name: str | None = None,
        overrides: Mapping[str, Any] | None = None,
    ) -> PolicyModel:
        """Build the method's model; the method's own fixed overrides (the ablated part)
        cannot be changed by the caller."""
        return self.build(config_name or self.default_config, stats, self._merged(overrides))

    def _merged(self, overrides: Mapping[str, Any] | None) -> dict[str, Any]:
        merged = dict(overrides or {})
        clash = sorted(set(merged) & set(self.fixed_overrides))
        if clash:
            raise ValueError(f"method {self.name!r} fixes {clash}; choose another method instead")
        merged.update(self.fixed_overrides)
        return merged

    def export(
        self, model: PolicyModel, directory: str | Path, position_steps: str = "target"
    ) -> Path:
        """Save `model` for evaluation and serving, tagged with this method's name and where
        its demonstrations' position actions start (`tacvla.sim.env.POSITION_STEPS`)."""
        directory = Path(directory)
        self.save(_unwrap(model), directory)
        tag = {"method": self.name, POSITION_STEPS_KEY: position_steps}
        add_file(directory, METHOD_FILE, json.dumps(tag, indent=2))
        return directory


_REGISTRY: dict[str, Method] = {}


def register(method: Method) -> Method:
    """Add `method` to the registry (tests register small fakes this way)."""
    _REGISTRY[method.name] = method
    return method


class UnknownMethodError(KeyError, ValueError):
    """A method id that is not registered: a lookup miss (KeyError) and bad user input
    (ValueError, which `tacvla` reports as one line)."""

    def __str__(self) -> str:  # KeyError's own would quote the message
        return str(self.args[0])


def get_method(name: str) -> Method:
    """The registered method called `name`; the error lists the known ones."""
    if name not in _REGISTRY:
        raise UnknownMethodError(f"unknown method {name!r}; known methods: {sorted(_REGISTRY)}")
    return _REGISTRY[name]


def method_names() -> tuple[str, ...]:
    """Every registered method id, in registration order."""
    return tuple(_REGISTRY)


def exported_position_steps(directory: str | Path) -> str | None:
    """Where the position actions of the policy exported to `directory` start, as its
    demonstrations' did; None for a policy exported before `METHOD_FILE` recorded it (or
    no exported policy: `load_exported` says why)."""
    path = Path(directory) / METHOD_FILE
    if not path.is_file():
        return None
    tag = read_json(path)
    value = tag.get(POSITION_STEPS_KEY) if isinstance(tag, dict) else None
    return None if value is None else str(value)


def load_exported(directory: str | Path) -> tuple[Method, PolicyModel]:
    """Read a folder written by `Method.export`: (method, model in eval mode)."""
    directory = Path(directory)
    tag = directory / METHOD_FILE
    if not tag.is_file():
        raise FileNotFoundError(
            f"{str(directory)!r} has no {METHOD_FILE}; pass a policy exported by `tacvla train`"
        )
    tagged = read_json(tag)
    name = tagged.get("method") if isinstance(tagged, dict) else None
    if name not in _REGISTRY:
        raise CheckpointError(f"{tag}: method {name!r} is not one of {sorted(_REGISTRY)}")
    method = _REGISTRY[name]
    model = method.load(directory)
    if isinstance(model, torch.nn.Module):
        model.eval()
    return method, model


def _unwrap(model: Any) -> Any:
    # DistributedDataParallel and the trainer's loss wrapper both keep the model in `.module`.
    while hasattr(model, "module") and isinstance(model.module, torch.nn.Module):
        model = model.module
    return model


# --- TacVLA and its ablations: one model, three gate settings ------------------------------


def _build_tacvla(
    config_name: str, stats: Mapping[str, Any], overrides: Mapping[str, Any]
) -> PolicyModel:
    from tacvla.model import build_policy_model

    return build_policy_model(config_name, stats, **overrides)


def _tacvla_config(config_name: str, overrides: Mapping[str, Any]) -> Any:
    from tacvla.model import get_config
    from tacvla.model.build import apply_overrides

    return apply_overrides(get_config(config_name), overrides)


def _tacvla_chunking(config: Any) -> Chunking:
    # Half the chunk runs before re-planning (5 of 10 at the paper's H), as the baselines'
    # published 8 of 16 and as `tacvla eval` assumes for a remote policy.
    return Chunking(1, config.action_horizon, max(1, config.action_horizon // 2))


def _tacvla_frame_encoder(config: Any) -> Any:
    from tacvla.model.build import frame_encoder

    return frame_encoder(config.vision)


def _tacvla_trains_on_pose(config: Any) -> bool:
    return bool(config.pose_auxiliary_weight > 0)


def _save_tacvla(model: Any, directory: Path) -> Any:
    from tacvla.model import save_pretrained

    return save_pretrained(model, directory)


def _load_tacvla(directory: Path) -> PolicyModel:
    from tacvla.model import load_pretrained

    return load_pretrained(directory)


def _wrap_tacvla(model: Any) -> ChunkPolicy:
    from tacvla.model.inference import TacVLAChunkPolicy

    return TacVLAChunkPolicy(model)


# pi0.5 fine-tuning uses AdamW (0.9, 0.95), clip 1.0 and peak 2.5e-5 from pretrained weights.
_PI05_OPTIMIZER = OptimizerDefaults(
    lr=2.5e-5, betas=(0.9, 0.95), weight_decay=1e-10, ema_decay=None
)


def _tacvla_method(
    name: str, label: str, description: str, fixed: Mapping[str, Any], **extra: Any
) -> Method:
    """A method on the TacVLA model that fixes `fixed` (its tactile mode, at least)."""
    return Method(
        name=name,
        label=label,
        description=description,
        default_config="tiny",
        optimizer=_PI05_OPTIMIZER,
        build=_build_tacvla,
        save=_save_tacvla,
        load=_load_tacvla,
        wrap=_wrap_tacvla,
        resolve_config=_tacvla_config,
        chunking=_tacvla_chunking,
        supports_lora=True,
        fixed_overrides=dict(fixed),
        frame_encoder=_tacvla_frame_encoder,
        **extra,
    )


for _name, _label, _mode, _text in (
    ("tacvla", "TacVLA", "gated", "tactile tokens behind the contact-aware gate"),
    ("no_gating", "pi0.5 + tactile, no gating", "ungated", "tactile tokens always attended"),
    ("no_tactile", "pi0.5 (no tactile)", "none", "fine-tuned pi0.5 without tactile tokens"),
    # Beyond the paper: the binary gate times a learned weight on touch (tacvla.model.gate).
    ("tacvla_graded", "TacVLA, graded gate", "graded", "binary gate x learned touch weight"),
):
    register(
        _tacvla_method(
            _name, _label, _text, {"tactile_mode": _mode}, trains_on_pose=_tacvla_trains_on_pose
        )
    )


# --- Baselines: Diffusion Policy and DP3, both with the same tactile input -----------------


def _build_diffusion_policy(
    config_name: str, stats: Mapping[str, Any], overrides: Mapping[str, Any]
) -> PolicyModel:
    from tacvla.baselines import build_diffusion_policy

    return build_diffusion_policy(config_name, stats, **overrides)


def _build_dp3(
    config_name: str, stats: Mapping[str, Any], overrides: Mapping[str, Any]
) -> PolicyModel:
    from tacvla.baselines import build_dp3

    return build_dp3(config_name, stats, **overrides)


def _diffusion_policy_config(config_name: str, overrides: Mapping[str, Any]) -> Any:
    from tacvla.baselines import DP_CONFIGS
    from tacvla.baselines.config import resolve_config

    return resolve_config(DP_CONFIGS, config_name, overrides)


def _dp3_config(config_name: str, overrides: Mapping[str, Any]) -> Any:
    from tacvla.baselines import DP3_CONFIGS
    from tacvla.baselines.config import resolve_config

    return resolve_config(DP3_CONFIGS, config_name, overrides)


def _diffusion_policy_frame_encoder(config: Any) -> Any:
    # `dp_effnet`: the frozen tower's cells, cached per frame as for tiny-effnet.
    if config.vision != "efficientnet_lite0":
        return None
    from tacvla.model.build import frame_encoder
    from tacvla.model.configs import EFFICIENTNET_VISION

    return frame_encoder(EFFICIENTNET_VISION)


def _baseline_chunking(config: Any) -> Chunking:
    return Chunking(config.n_obs_steps, config.horizon, config.execute_steps)


def _save_baseline(model: Any, directory: Path) -> Any:
    from tacvla.baselines import save_baseline

    return save_baseline(model, directory)


def _load_baseline(directory: Path) -> PolicyModel:
    from tacvla.baselines import load_baseline

    return load_baseline(directory)


def _wrap_baseline(model: Any) -> ChunkPolicy:
    from tacvla.baselines import DiffusionChunkPolicy

    return DiffusionChunkPolicy(model)


# Diffusion Policy's public recipe: AdamW 1e-4, an EMA of the weights warming up with power
# 0.75 to at most 0.9999 (its EMAModel; DP3 trains the same way).
_DP_OPTIMIZER = OptimizerDefaults(
    lr=1e-4, betas=(0.95, 0.999), weight_decay=1e-6, ema_decay=0.9999, ema_power=0.75
)

register(
    Method(
        name="diffusion_policy",
        label="Diffusion Policy + tactile",
        description="Diffusion Policy (CNN) with multi-view images + tactile",
        default_config="dp_small",
        optimizer=_DP_OPTIMIZER,
        build=_build_diffusion_policy,
        save=_save_baseline,
        load=_load_baseline,
        wrap=_wrap_baseline,
        resolve_config=_diffusion_policy_config,
        chunking=_baseline_chunking,
        frame_encoder=_diffusion_policy_frame_encoder,
    )
)
_DP3 = register(
    Method(
        name="dp3",
        label="3D Diffusion Policy + tactile",
        description="3D Diffusion Policy with point cloud + tactile",
        default_config="dp3_small",
        optimizer=_DP_OPTIMIZER,
        build=_build_dp3,
        save=_save_baseline,
        load=_load_baseline,
        wrap=_wrap_baseline,
        resolve_config=_dp3_config,
        chunking=_baseline_chunking,
        point_cloud=True,
        reads_images=False,
    )
)


# --- Diagnostic methods (results/diagnosis/): read the privileged object pose --------------
# Never benchmarked: no deployed policy sees `keys.ENVIRONMENT_STATE`. They locate a failure
# between the data and action interface, perception, and reading the state.


def _privileged_mlp_config(config_name: str, overrides: Mapping[str, Any]) -> Any:
    from tacvla.diagnostics import privileged_mlp_config

    return privileged_mlp_config(config_name, overrides)


def _build_privileged_mlp(
    config_name: str, stats: Mapping[str, Any], overrides: Mapping[str, Any]
) -> PolicyModel:
    from tacvla.diagnostics import build_privileged_mlp

    return build_privileged_mlp(config_name, stats, **overrides)


def _save_privileged_mlp(model: Any, directory: Path) -> Any:
    from tacvla.diagnostics import save_privileged_mlp

    return save_privileged_mlp(model, directory)


def _load_privileged_mlp(directory: Path) -> PolicyModel:
    from tacvla.diagnostics import load_privileged_mlp

    return load_privileged_mlp(directory)


def _privileged_mlp_chunking(config: Any) -> Chunking:
    # TacVLA's chunks and broker; the history is the config's (1 frame, as TacVLA's, unless set)
    return replace(_tacvla_chunking(config), n_obs_steps=config.n_obs_steps)


def _wrap_privileged_mlp(model: Any) -> ChunkPolicy:
    from tacvla.diagnostics import PrivilegedChunkPolicy

    return PrivilegedChunkPolicy(model)


register(
    Method(
        name="privileged_mlp",
        label="privileged-state MLP (diagnostic)",
        description="object pose + state + tactile -> chunk, MSE: the data's upper bound",
        default_config="default",
        optimizer=OptimizerDefaults(lr=1e-3, betas=(0.9, 0.999), weight_decay=1e-4, ema_decay=None),
        build=_build_privileged_mlp,
        save=_save_privileged_mlp,
        load=_load_privileged_mlp,
        wrap=_wrap_privileged_mlp,
        resolve_config=_privileged_mlp_config,
        chunking=_privileged_mlp_chunking,
        environment_state=True,
        reads_images=False,
        gates_on_contact=False,  # reads the tactile map, has no gate
    )
)
# DP3's head and history on the object pose: rung 1 with a diffusion head (multimodal, 16
# actions, 8 run, two frames) beside the MLP's regression.
register(
    replace(
        _DP3,
        name="dp3_privileged",
        label="DP3 head + object pose (diagnostic)",
        description="object pose + state + tactile -> DP3's U-Net diffusion head",
        point_cloud=False,
        environment_state=True,
        fixed_overrides={"scene": "object_pose"},
    )
)
# The no-tactile twin measures what touch adds once the pose is given.
for _name, _label, _mode in (
    ("tacvla_privileged", "TacVLA + object pose (diagnostic)", "gated"),
    ("no_tactile_privileged", "pi0.5 (no tactile) + object pose (diagnostic)", "none"),
):
    register(
        _tacvla_method(
            _name,
            _label,
            f"{_label.split(' + ')[0]} with the privileged object pose appended to its state",
            {"tactile_mode": _mode, "privileged_state": True},
            environment_state=True,
        )
    )
