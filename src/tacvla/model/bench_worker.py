"""One code version's latency variants in a process of their own, for `tacvla bench latency
--baseline REV`: the parent starts this file with `python -P` and PYTHONPATH set to the
checkout under test (a second checkout for the baseline), so `tacvla` below is that
version's package. It must only use what every measured version has:
`tacvla.model.bench._variants(LatencyArgs(...))`, and for `training_step`, building a
method's model, `fake_batch` and `compute_loss`.

Protocol, one JSON object per line: the parent writes {"time": name}, {"reference": config}
or {"quit": true}; the worker answers a line starting with `REPLY_TAG`: {"wall_ms",
"cpu_ms"} of one call, or {"actions": {case: nested lists}} (`reference_actions`). The
parent blocks on the reply, so only one process computes at a time.
"""

from __future__ import annotations

import json
import sys
import time
from typing import Any

REPLY_TAG = "@latency-worker "
TRAIN_STEP = "train-step"
# The full benchmark profile's TacVLA run (`tacvla.benchmark.profiles`): tiny-effnet on
# cached EfficientNet cells, the state as one token, batch 32, the in-box prompt.
TRAIN_STEP_OVERRIDES = {"max_state_dim": 32, "state_input": "token", "sampling_noise_scale": 0}
TRAIN_STEP_BATCH = 32


def timed_call(fn: Any) -> dict[str, float]:
    """Wall and CPU (all threads of this process) milliseconds of one call of `fn`."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return {
        "wall_ms": (time.perf_counter() - wall) * 1000,
        "cpu_ms": (time.process_time() - cpu) * 1000,
    }


def training_step() -> Any:
    """One training step (loss, backward, AdamW) of the full profile's TacVLA model on a
    fixed batch, defined here, not in the measured version, so that every version times
    the same step."""
    import torch

    from tacvla import keys
    from tacvla.methods import get_method
    from tacvla.model.fakes import fake_batch, fake_stats
    from tacvla.task_facts import IN_BOX

    torch.manual_seed(0)
    model: Any = get_method("tacvla").build_model(
        fake_stats(17, 7), "tiny-effnet", TRAIN_STEP_OVERRIDES
    )  # in-box's 17 state and 7 action dims
    config = model.config
    batch = fake_batch(config, TRAIN_STEP_BATCH, 17, 7, touching=True)
    cells = config.vision.image_size // config.vision.patch_size
    generator = torch.Generator().manual_seed(0)
    for cam in config.cameras:
        del batch[keys.image_key(cam)]
        batch[keys.image_feature_key(cam)] = torch.rand(
            TRAIN_STEP_BATCH, cells, cells, config.vision.width, generator=generator
        )
    batch[keys.PROMPT] = [IN_BOX.prompt] * TRAIN_STEP_BATCH
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)

    def step() -> None:
        loss = model.compute_loss(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


def reference_actions(config: str) -> dict[str, list[Any]]:
    """Action chunks of fixed models from fixed noise, to compare code versions: `config`
    with its adaRMS layers randomized (at their zero initialization the expert ignores the
    prefix, which would hide most differences), a batch of 2 in and out of contact, with
    and without the KV cache, with closed-gate tokens dropped, and without tactile tokens."""
    import torch

    from tacvla.model.build import build_policy_model
    from tacvla.model.expert import AdaRMSNorm
    from tacvla.model.fakes import fake_batch, fake_stats

    chunks: dict[str, list[Any]] = {}
    for mode in ("gated", "none"):
        torch.manual_seed(0)
        model = build_policy_model(config, fake_stats(8, 7), tactile_mode=mode).eval()
        generator = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for module in model.modules():
                if isinstance(module, AdaRMSNorm):
                    for param, std in ((module.dense.weight, 0.05), (module.dense.bias, 0.5)):
                        param.copy_(torch.randn(param.shape, generator=generator) * std)
        shape = (2, model.config.action_horizon, model.config.max_action_dim)
        for touching in (True, False) if mode == "gated" else (True,):
            obs = model.make_observation(fake_batch(model.config, 2, 8, 7, touching=touching))
            noise = torch.randn(shape, generator=generator)
            name = f"{mode}-{'contact' if touching else 'free'}"
            chunks[f"{name}-cached"] = model.sample(obs, noise=noise).actions.tolist()
            chunks[f"{name}-recompute"] = model.sample(
                obs, noise=noise, use_kv_cache=False
            ).actions.tolist()
            if not touching:
                chunks[f"{name}-dropped"] = model.sample(
                    obs, noise=noise, drop_closed_tactile=True
                ).actions.tolist()
    return chunks


def serve(options: dict[str, Any]) -> None:
    import torch

    import tacvla
    from tacvla.model.bench import LatencyArgs, _variants

    torch.set_num_threads(options.pop("threads"))
    train = options.pop("train")
    variants = _variants(LatencyArgs(**options))
    if train:
        variants[TRAIN_STEP] = training_step()
    ready = {"ready": list(variants), "package": tacvla.__file__}
    print(REPLY_TAG + json.dumps(ready), flush=True)
    for line in sys.stdin:
        request = json.loads(line)
        if request.get("quit"):
            return
        if "time" in request:
            reply: dict[str, Any] = timed_call(variants[request["time"]])
        else:
            reply = {"actions": reference_actions(request["reference"])}
        print(REPLY_TAG + json.dumps(reply), flush=True)


if __name__ == "__main__":
    serve(json.loads(sys.argv[1]))
