"""Block-GMOM cost on the PPO actor (issue targets: block gradients <= 1.5x one forward+backward,
a full GMOM step <= 2.0x a plain Adam step). Run: pytest benchmarks/test_bench_gmom.py --benchmark-only
"""

import functools

import torch

from robustgrad import GMOMOptimizer
from robustgrad.grad_sample import GroupGradients, SampleGroups
from common import Actor, warm_benchmark

BATCH, BLOCKS = 64, 8
def make(hidden):
    torch.manual_seed(0)
    actor = Actor(hidden)
    batch = torch.randn(BATCH, 17), torch.randn(BATCH, 6), torch.randn(BATCH) - 5, torch.randn(BATCH)

    def loss():
        obs, action, old_logp, adv = batch
        return -(actor(obs, action) - old_logp).exp() * adv

    return actor, list(actor.parameters()), loss


def test_block_grads_baseline_forward_backward(benchmark, hidden):
    benchmark.group = f"block gradients H={hidden}"
    _, params, loss = make(hidden)
    warm_benchmark(benchmark, lambda: torch.autograd.grad(loss().mean(), params))


def test_block_grads_robustgrad_engine(benchmark, hidden):
    benchmark.group = f"block gradients H={hidden}"
    _, params, loss = make(hidden)
    engine, groups = GroupGradients(params), SampleGroups(BATCH, BLOCKS)
    warm_benchmark(benchmark, lambda: engine.group_gradients(loss(), groups))


def test_block_grads_anchor_batched_autograd(benchmark, hidden):
    benchmark.group = f"block gradients H={hidden}"
    _, params, loss = make(hidden)
    engine, groups = GroupGradients(params, exact=True), SampleGroups(BATCH, BLOCKS)
    warm_benchmark(benchmark, lambda: engine.group_gradients(loss(), groups))


def test_block_grads_anchor_separate_backwards(benchmark, hidden):
    benchmark.group = f"block gradients H={hidden}"
    _, params, loss = make(hidden)
    blocks = torch.arange(BATCH).tensor_split(BLOCKS)

    def separate():
        per_sample = loss()
        return [torch.autograd.grad(per_sample[i].mean(), params, retain_graph=True) for i in blocks]

    warm_benchmark(benchmark, separate)


def test_step_baseline_adam(benchmark, hidden):
    benchmark.group = f"optimizer step H={hidden}"
    actor, _, loss = make(hidden)
    adam = torch.optim.Adam(actor.parameters(), lr=8e-5)

    def step():
        adam.zero_grad()
        loss().mean().backward()
        adam.step()

    warm_benchmark(benchmark, step)


def test_step_gmom_sgd_inner(benchmark, hidden):
    benchmark.group = f"optimizer step H={hidden}"
    actor, _, loss = make(hidden)
    opt = GMOMOptimizer(torch.optim.Adam(actor.parameters(), lr=8e-5), num_blocks=BLOCKS,
                        inner=functools.partial(torch.optim.SGD, lr=1.0), max_iter=100)

    def step():
        opt.zero_grad()
        opt.backward(loss())
        opt.step()

    warm_benchmark(benchmark, step)
