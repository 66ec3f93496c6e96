"""The simulated tactile pad: MuJoCo contact forces -> a 15 x 8 map of sensor counts.

MuJoCo reports contacts as points, so a pressed object would light one or two taxels. The
pad instead spreads the contacts' normal force over the taxel centres: evenly over the
region the contact points span, plus a normalized Gaussian kernel around each point (total
force is conserved exactly), which lights a patch the size of the pressed area. A sensor
model then turns newtons into what a piezoresistive pad read through an 8-bit ADC gives
after the usual host calibration (REFERENCE section 6):

    raw   = quantize(clip(baseline + drift + COUNTS_PER_NEWTON * force + noise, 0, 255))
    value = clip(raw - calibrated_baseline - noise_floor, 0, inf)

where `calibrated_baseline` is the median of the first `calibration_frames` unloaded frames.
Output: float32 (15, 8) counts on the 0-255 scale, baseline-subtracted, non-negative.

Layout: rows run along the finger (row 0 nearest the fingertip), columns across it. Force to
counts: COUNTS_PER_NEWTON counts per newton on one taxel, before saturation.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from tacvla import keys
from tacvla.contact_rule import SIM_PAD, ContactRule
from tacvla.sim import scene

ROWS, COLS = keys.TACTILE_SHAPE
COUNTS_PER_NEWTON = 150.0  # one taxel saturates near 1.6 N (a 23 N grasp spreads ~0.2 N)
ADC_MAX = 255.0
PATCH_SHARE = 0.8  # share of a contact's force spread evenly over its touching region


@dataclass(frozen=True)
class SensorConfig:
    """Sensor model of the pad (counts are 8-bit ADC units)."""

    counts_per_newton: float = COUNTS_PER_NEWTON
    kernel_sigma: float = 0.0025  # m, spread of one contact point over the taxel centres
    baseline_mean: float = 20.0  # unloaded raw reading
    baseline_spread: float = 4.0  # per-taxel spread of the unloaded reading
    noise_std: float = 0.8  # counts, white noise per frame
    drift_std: float = 0.03  # counts per frame, random walk of every taxel's baseline
    drift_rate: float = 0.0  # counts per frame, a systematic offset drift (fault injection)
    noise_floor: float = 3.0  # counts subtracted after the baseline, as hosts do
    calibration_frames: int = 30
    dead_fraction: float = 0.0  # fraction of taxels that always read their baseline (fault)
    # The contact rule calibrated for this sensor model (see `tacvla.contact_rule.SIM_PAD`);
    # `tacvla collect` records it with the demonstrations.
    contact_rule: ContactRule = SIM_PAD


def taxel_centres() -> np.ndarray:
    """Taxel centres (15, 8, 2) in the pad geom's frame as (x across, z along) metres."""
    half_x, _, half_z = scene.PAD_HALF_SIZE
    xs = np.linspace(-half_x, half_x, COLS + 1)
    zs = np.linspace(half_z, -half_z, ROWS + 1)  # row 0 at +z: the fingertip end
    x_centres = (xs[:-1] + xs[1:]) / 2
    z_centres = (zs[:-1] + zs[1:]) / 2
    grid_z, grid_x = np.meshgrid(z_centres, x_centres, indexing="ij")
    return np.stack([grid_x, grid_z], axis=-1)


def spread_force(
    points: np.ndarray, forces: np.ndarray, sigma: float, patch_share: float = PATCH_SHARE
) -> np.ndarray:
    """Spread point forces over the taxels.

    points: (N, 2) contact positions (x, z) in the pad frame; forces: (N,) normal forces (N).
    MuJoCo puts a flat-on-flat contact's points at the corners of the touching region, so
    `patch_share` of the total force is spread uniformly over the rectangle those points
    span (grown by `sigma`) and the rest with a Gaussian kernel around each point.
    Returns (15, 8) newtons whose sum equals `forces.sum()`.
    """
    centres = taxel_centres().reshape(-1, 2)  # (120, 2)
    out = np.zeros(ROWS * COLS)
    if len(points) == 0:
        return out.reshape(ROWS, COLS)
    for point, force in zip(points, forces, strict=True):
        d2 = np.sum((centres - point) ** 2, axis=-1)  # (120,)
        weights = np.exp(-0.5 * d2 / sigma**2)
        out += (1.0 - patch_share) * force * weights / weights.sum()
    low, high = points.min(axis=0) - sigma, points.max(axis=0) + sigma
    inside = np.all((centres >= low) & (centres <= high), axis=-1)  # (120,)
    if not inside.any():  # a patch smaller than one taxel: its nearest taxel
        inside[np.argmin(np.sum((centres - points.mean(axis=0)) ** 2, axis=-1))] = True
    out += patch_share * forces.sum() * inside / inside.sum()
    return out.reshape(ROWS, COLS)


class TactilePad:
    """The 15 x 8 pad on the left finger. Call `reset(rng)` per episode, `read(data)` per
    frame (10 Hz); `force_map(data)` is the noise-free force in newtons."""

    def __init__(self, model: mujoco.MjModel, config: SensorConfig = SensorConfig()):
        self.model, self.config = model, config
        self.geom_id = model.geom(scene.PAD_GEOM).id
        self._wrench = np.zeros(6)
        self.reset(np.random.default_rng(0))

    def reset(self, rng: np.random.Generator) -> None:
        """New per-taxel baselines, zero drift, and the host's calibration on unloaded frames."""
        cfg = self.config
        self.rng = rng
        self.baseline = cfg.baseline_mean + cfg.baseline_spread * rng.standard_normal((ROWS, COLS))
        self.drift = np.zeros((ROWS, COLS))
        self.dead = rng.random((ROWS, COLS)) < cfg.dead_fraction
        frames = [self._raw(np.zeros((ROWS, COLS))) for _ in range(cfg.calibration_frames)]
        self.calibration = np.median(frames, axis=0)

    def contacts(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Contacts touching the pad: positions (N, 2) in the pad frame (x, z), normal forces
        (N,) in newtons, from `mj_contactForce`."""
        points, forces = [], []
        xpos, xmat = data.geom_xpos[self.geom_id], data.geom_xmat[self.geom_id].reshape(3, 3)
        for i in range(data.ncon):
            contact = data.contact[i]
            if self.geom_id not in (contact.geom1, contact.geom2):
                continue
            mujoco.mj_contactForce(self.model, data, i, self._wrench)
            local = xmat.T @ (contact.pos - xpos)
            points.append(local[[0, 2]])
            forces.append(self._wrench[0])  # normal component of the contact frame
        return np.reshape(points, (-1, 2)), np.asarray(forces, dtype=float)

    def force_map(self, data: mujoco.MjData) -> np.ndarray:
        """Noise-free normal force per taxel (15, 8) in newtons, before the sensor model."""
        points, forces = self.contacts(data)
        return spread_force(points, forces, self.config.kernel_sigma)

    def _raw(self, force: np.ndarray) -> np.ndarray:
        cfg = self.config
        signal = np.where(self.dead, 0.0, cfg.counts_per_newton * force)
        noise = cfg.noise_std * self.rng.standard_normal((ROWS, COLS))
        return np.round(np.clip(self.baseline + self.drift + signal + noise, 0.0, ADC_MAX))

    def read(self, data: mujoco.MjData) -> np.ndarray:
        """One calibrated frame, float32 (15, 8), and advance the slow drift."""
        cfg = self.config
        raw = self._raw(self.force_map(data))
        self.drift += cfg.drift_rate + cfg.drift_std * self.rng.standard_normal((ROWS, COLS))
        value = np.clip(raw - self.calibration - cfg.noise_floor, 0.0, None)
        return value.astype(np.float32)
