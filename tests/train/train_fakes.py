"""A tiny `PolicyModel` and dataset that exercise the training loop in milliseconds."""

from __future__ import annotations

from pathlib import Path

import torch

from tacvla import keys
from tacvla.checkpoint import load_checkpoint, save_checkpoint
from tacvla.methods import Chunking, Method, OptimizerDefaults

STATE_DIM, ACTION_DIM, HORIZON = 4, 3, 5


class FakeModel(torch.nn.Module):
    """Linear state -> chunk regressor; `noisy` adds input noise so the loss draws from the
    global RNG the way flow matching does."""

    def __init__(self, stats, noisy: bool = True):
        super().__init__()
        self.config = None  # the fake method resolves every config to None
        self.noisy = noisy
        self.register_buffer("state_mean", torch.tensor(stats["state_mean"], dtype=torch.float32))
        self.net = torch.nn.Sequential(
            torch.nn.Linear(STATE_DIM, 16),
            torch.nn.Tanh(),
            torch.nn.Linear(16, HORIZON * ACTION_DIM),
        )

    def compute_loss(self, batch):
        state = batch[keys.STATE] - self.state_mean  # (B, S)
        if self.noisy:
            state = state + 0.1 * torch.randn_like(state)
        pred = self.net(state).view(-1, HORIZON, ACTION_DIM)  # (B, H, A)
        return torch.nn.functional.mse_loss(pred, batch[keys.ACTION])

    def sample_actions(self, batch):
        return self.net(batch[keys.STATE] - self.state_mean).view(-1, HORIZON, ACTION_DIM)


class FakeDataset(torch.utils.data.Dataset):
    def __init__(self, n: int = 40, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.state = torch.randn(n, STATE_DIM, generator=g)
        mixing = torch.randn(STATE_DIM, HORIZON * ACTION_DIM, generator=g)
        # A learnable target: the chunk is a fixed function of the state.
        self.action = torch.tanh(self.state @ mixing).view(n, HORIZON, ACTION_DIM)

    def __len__(self):
        return len(self.state)

    def __getitem__(self, i):
        return {keys.STATE: self.state[i], keys.ACTION: self.action[i], keys.PROMPT: "do it"}


def collate(items):
    return {
        keys.STATE: torch.stack([x[keys.STATE] for x in items]),
        keys.ACTION: torch.stack([x[keys.ACTION] for x in items]),
        keys.PROMPT: [x[keys.PROMPT] for x in items],
    }


FAKE_STATS = {"state_mean": [0.1, -0.2, 0.0, 0.3]}


def _save(model, directory: Path):
    save_checkpoint(directory, model.state_dict(), {"noisy": model.noisy})


def _load(directory: Path):
    tensors, config = load_checkpoint(directory)
    model = FakeModel({"state_mean": tensors["state_mean"].tolist()}, noisy=config["noisy"])
    model.load_state_dict(tensors)
    return model


def fake_method(
    noisy: bool = True, ema_decay: float | None = None, ema_power: float | None = None
) -> Method:
    return Method(
        name="fake",
        label="Fake",
        description="test double",
        default_config="fake",
        optimizer=OptimizerDefaults(
            lr=1e-2, betas=(0.9, 0.95), weight_decay=0.0, ema_decay=ema_decay, ema_power=ema_power
        ),
        build=lambda name, stats, overrides: FakeModel(stats, noisy=noisy),
        save=_save,
        load=_load,
        wrap=lambda model: model,
        resolve_config=lambda name, overrides: None,
        chunking=lambda config: Chunking(n_obs_steps=1, action_horizon=HORIZON, execute_steps=2),
    )


# --- a small recorded dataset for the real methods (tiny TacVLA, Diffusion Policy) ----------

# Reduced sizes that keep a real method's training step in tens of milliseconds.
REAL_METHOD_OVERRIDES: dict[str, tuple[str, ...]] = {
    "tacvla": ("max_state_dim=8", "action_horizon=4"),
    "diffusion_policy": ("unet.down_dims=[16,32]", "resnet_width=8", "image_feature_dim=16"),
}


def write_tiny_dataset(
    root: Path, episodes: int = 2, length: int = 10, extra_info: dict | None = None
) -> Path:
    """A LeRobot v3 dataset of random 32 px frames (state 4, action 3), pressed now and then;
    `extra_info` as the writer's (what `tacvla collect` records of its demonstrations)."""
    import numpy as np

    from tacvla.data.lerobot_v3 import LeRobotV3Writer

    features = {
        key: {"dtype": "video", "shape": [32, 32, 3], "names": None} for key in keys.IMAGE_KEYS
    }
    features[keys.STATE] = {"dtype": "float32", "shape": [STATE_DIM], "names": None}
    features[keys.TACTILE] = {"dtype": "float32", "shape": list(keys.TACTILE_SHAPE)}
    features[keys.ACTION] = {"dtype": "float32", "shape": [ACTION_DIM], "names": None}
    rng = np.random.default_rng(0)
    with LeRobotV3Writer(root, keys.FPS, features, extra_info=extra_info) as writer:
        for _ in range(episodes):
            for frame in range(length):
                tactile = np.zeros(keys.TACTILE_SHAPE, np.float32)
                tactile[4:8, 2:6] = 60.0 * (frame % 3 == 0)  # closes the gate every third frame
                writer.add_frame(
                    {
                        **{k: rng.integers(0, 256, (32, 32, 3), np.uint8) for k in keys.IMAGE_KEYS},
                        keys.STATE: rng.standard_normal(STATE_DIM).astype(np.float32),
                        keys.TACTILE: tactile,
                        keys.ACTION: rng.standard_normal(ACTION_DIM).astype(np.float32),
                    }
                )
            writer.save_episode("Pick it up.")
    return root
