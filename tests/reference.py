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


def weiszfeld(points, max_iter=100_000, tol=1e-15):
    """Reference geometric median of ``points [b, D]``: the plain Weiszfeld loop (App. C, Alg. 3) in float64,
    started at the mean and run until a step is below ``tol`` relative to the iterate (machine precision).
    Written out here, independent of robustgrad.median."""
    x = points.double()
    z = x.mean(0)
    for _ in range(max_iter):
        inverse = 1.0 / (x - z).norm(dim=1).clamp_min(1e-300)
        new = (inverse[:, None] * x).sum(0) / inverse.sum()
        done = (new - z).norm() <= tol * new.norm()
        z = new
        if done:
            break
    return z.to(points.dtype)


def median_residual(z, points):
    """‖Σ_i (z − μ_i)/‖z − μ_i‖‖ / b: the first-order condition of the geometric median, 0 exactly at it (for z
    away from every point), and of order 1 at any other point such as the mean of skewed points."""
    x = points.double()
    diff = z.double() - x
    return float((diff / diff.norm(dim=1, keepdim=True)).sum(0).norm() / x.shape[0])
