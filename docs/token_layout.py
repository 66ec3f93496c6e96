"""Draw the token layout and attention mask of TacVLA's prefix and suffix (README figure).

Run: python docs/token_layout.py  (writes docs/token_layout.png)
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

# Illustrative block sizes (not to scale): images, language + state, tactile, actions.
BLOCKS = [("front image", 6, "#4c72b0"), ("wrist image", 6, "#55a868"),
          ("language + state", 5, "#c44e52"), ("tactile (36)", 4, "#dd8452"),
          ("actions (H)", 4, "#8172b2")]  # fmt: skip


def attention_mask(contact: bool) -> np.ndarray:
    """Block mask: 1 where query row may attend key column (pi0.5 ar-mask rule + gate)."""
    sizes = [n for _, n, _ in BLOCKS]
    ar = np.concatenate([np.zeros(sum(sizes[:4])), [1], np.zeros(sizes[4] - 1)])
    cum = np.cumsum(ar)
    mask = (cum[None, :] <= cum[:, None]).astype(float)
    if not contact:
        start, stop = sum(sizes[:3]), sum(sizes[:4])
        mask[:, start:stop] = 0  # nobody attends to the tactile tokens ...
        mask[start:stop, start:stop] = np.eye(stop - start)  # ... they only see themselves
    return mask


def main() -> None:
    fig, axes = plt.subplots(1, 2, figsize=(9, 4.6))
    for ax, contact in zip(axes, (True, False), strict=True):
        mask = attention_mask(contact)
        ax.imshow(mask, cmap="Greys", vmin=0, vmax=1.6)
        edges = np.cumsum([0] + [n for _, n, _ in BLOCKS]) - 0.5
        for e in edges[1:-1]:
            ax.axhline(e, color="w", lw=1.5)
            ax.axvline(e, color="w", lw=1.5)
        centres = (edges[:-1] + edges[1:]) / 2
        ax.set_xticks(centres, [name for name, _, _ in BLOCKS], rotation=45, ha="right")
        ax.set_yticks(centres, [name for name, _, _ in BLOCKS])
        for tick, (_, _, colour) in zip(ax.get_xticklabels(), BLOCKS, strict=True):
            tick.set_color(colour)
        for tick, (_, _, colour) in zip(ax.get_yticklabels(), BLOCKS, strict=True):
            tick.set_color(colour)
        state = "contact (c = 1)" if contact else "no contact (c = 0): tactile masked + zeroed"
        ax.set_title(state, fontsize=10)
        ax.set_xlabel("key")
        ax.set_ylabel("query")
    fig.suptitle("TacVLA attention: bidirectional prefix, action suffix, contact-aware gate")
    fig.tight_layout()
    fig.savefig(Path(__file__).with_suffix(".png"), dpi=110)


if __name__ == "__main__":
    main()
