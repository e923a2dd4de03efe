"""Independent references the engine tests share."""

import torch


def block_loop(loss_fn, params, n, b):
    """Reference: one backward per block-mean loss."""
    loss = loss_fn()
    out = {p: [] for p in params}
    for block in torch.arange(n).tensor_split(b):
        grads = torch.autograd.grad(loss[block].mean(), params, retain_graph=True, allow_unused=True)
        for p, g in zip(params, grads):
            out[p].append(torch.zeros_like(p) if g is None else g)
    return {p: torch.stack(v) for p, v in out.items()}
