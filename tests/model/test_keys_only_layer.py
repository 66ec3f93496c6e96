"""Training skips the prefix's last layer past its keys and values (nothing reads that
layer's prefix output) without changing the loss or any gradient."""

from __future__ import annotations

import torch

from tacvla.model.policy import TacVLAPolicyModel


def _loss_and_grads(model: TacVLAPolicyModel, batch, full_prefix: bool):
    """(loss, {name: grad}, calls of the last backbone layer's MLP) of one training loss
    with fixed noise and flow time; `full_prefix` runs the prefix's last layer in full."""
    transformer = model.paligemma_with_expert
    calls = []
    hook = transformer.paligemma.model.language_model.layers[-1].mlp.register_forward_hook(
        lambda *_: calls.append(1)
    )
    original = transformer.forward

    def forward(*args, **kwargs):
        if full_prefix:
            kwargs["prefix_output"] = True
        return original(*args, **kwargs)

    transformer.forward = forward
    try:
        model.zero_grad(set_to_none=True)
        generator = torch.Generator().manual_seed(3)
        batch_size = batch["observation.state"].shape[0]
        shape = (batch_size, model.config.action_horizon, model.config.max_action_dim)
        noise = torch.randn(shape, generator=generator)
        time = torch.rand(batch_size, generator=generator)
        loss = model.compute_loss(batch, noise=noise, time=time)
        loss.backward()
    finally:
        transformer.forward = original
        hook.remove()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return loss.detach(), grads, len(calls)


def test_training_loss_and_gradients_match_the_full_prefix_pass(make_model, make_batch):
    model = make_model("tiny").train()
    batch = make_batch(model, 3, touching=True)
    loss, grads, mlp_calls = _loss_and_grads(model, batch, full_prefix=False)
    full_loss, full_grads, full_mlp_calls = _loss_and_grads(model, batch, full_prefix=True)
    assert (mlp_calls, full_mlp_calls) == (0, 1)  # the skip is taken, and only here
    torch.testing.assert_close(loss, full_loss, rtol=1e-5, atol=1e-6)
    # The skipped parameters get at most a zero gradient from the full pass: nothing reads
    # their output (the last layer's queries are one tensor there, hence q_proj's zeros).
    assert set(grads) <= set(full_grads)
    skipped = set(full_grads) - set(grads)
    assert skipped and all(not full_grads[name].any() for name in skipped)
    for name, grad in grads.items():
        torch.testing.assert_close(grad, full_grads[name], rtol=1e-4, atol=1e-6, msg=name)
