"""The contact rule, said once: contact when more than `min_count` taxels read above
`threshold` (paper, section III-B: a threshold-and-count gate on the raw tactile map).

The values depend on the pad, not on the model: counts per newton, noise and baseline
differ between the simulated pad and a real one. So each pad carries its rule (`SIM_PAD`,
`VITAC_PAD`), `tacvla collect` records the pad's rule in the dataset, training reads it
from there into the model config, and a served policy publishes the rule it was trained
with, so a mismatch with the pad it is given can be reported (`check_pad_rule`).

Light on purpose (numpy only): the simulator, the serial monitor and the server import it
without the model stack. `ContactRule.activity` / `.contact` take numpy arrays or torch
tensors alike (the operations are spelled the same in both).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ContactRule:
    """Contact = more than `min_count` taxels strictly above `threshold` (calibrated counts,
    0-255 scale, baseline and noise floor subtracted)."""

    threshold: float
    min_count: int

    def __post_init__(self) -> None:
        if self.min_count < 0:
            raise ValueError(f"contact min_count: expected >= 0, got {self.min_count}")
        # JSON and the command line give ints for floats and vice versa: normalize once.
        object.__setattr__(self, "threshold", float(self.threshold))
        object.__setattr__(self, "min_count", int(self.min_count))

    def activity(self, tactile: Any) -> Any:
        """Taxels above the threshold per frame: (..., rows, cols) -> (...), an int count
        (numpy) or an int64 tensor (torch)."""
        above = tactile > self.threshold
        if isinstance(above, np.ndarray):
            return np.count_nonzero(above, axis=(-2, -1))
        return above.flatten(-2).sum(-1)  # a torch.Tensor: (...,) int64

    def contact(self, tactile: Any) -> Any:
        """The contact flag per frame: (..., rows, cols) -> (...) bool (numpy or torch)."""
        return self.activity(tactile) > self.min_count

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> ContactRule:
        missing = sorted({"threshold", "min_count"} - set(values))
        if missing:
            raise ValueError(f"contact rule: missing {missing} in {dict(values)}")
        return cls(values["threshold"], values["min_count"])

    def __str__(self) -> str:
        return f"more than {self.min_count} taxels above {self.threshold:g}"


# The simulated pad reads 150 counts/N per taxel with 0.8-count noise and a 3-count noise
# floor (`tacvla.sim.tactile_pad`): free space reads exactly 0 almost always, and 5 counts
# is 0.033 N on one taxel, so the gate opens on a 2 x 2 patch at ~0.26 N.
SIM_PAD = ContactRule(threshold=5.0, min_count=2)
# A real piezoresistive 3D-ViTac-style pad (8-bit ADC, `tacvla.hardware.calibration`):
# noisier and drifting, so a higher threshold over a few more taxels. The paper publishes
# neither value.
VITAC_PAD = ContactRule(threshold=20.0, min_count=3)
PAD_RULES: dict[str, ContactRule] = {"sim": SIM_PAD, "3d-vitac": VITAC_PAD}
METADATA_KEY = "contact_rule"  # where a served policy's metadata publishes its rule


def metadata_rule(metadata: Mapping[str, Any]) -> ContactRule | None:
    """The rule a policy publishes in its metadata, None when it publishes none."""
    values = metadata.get(METADATA_KEY)
    return None if values is None else ContactRule.from_dict(values)


def check_pad_rule(policy_rule: ContactRule | None, pad_rule: ContactRule, where: str) -> bool:
    """True when a policy's contact rule is the pad's; otherwise log a warning naming both
    (the policy still runs: its gate then opens at a force it was not trained with).
    `policy_rule` None (a policy that publishes none) is not a mismatch."""
    if policy_rule is None or policy_rule == pad_rule:
        return True
    log.warning(
        "%s: the policy gates contact as %s (%s) but the pad's rule is %s (%s); its gate "
        "will open at a different force than in training",
        where,
        policy_rule,
        policy_rule.as_dict(),
        pad_rule,
        pad_rule.as_dict(),
    )
    return False
