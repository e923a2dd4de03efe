"""Block-GMOM and the other estimators of RobustOptimizer on the PPO actor (issue targets: block gradients <= 1.5x
one forward+backward, a full GMOM step <= 2.0x a plain Adam step, every estimator's step <= 2.0x, the clipped
mean's <= 1.6x). Run: pytest benchmarks/test_bench_gmom.py --benchmark-only

The step benchmarks run the PPO policy phase's pattern: 32 minibatches of 64 in turn, and every 320
steps (10 epochs) the actor's parameters go back to their initial values, so that every round sees the
same kind of data as a PPO update (a fixed batch stepped on thousands of times would drive the actor,
and the geometric median's work, somewhere no training goes). Times are the benchmarking thread's CPU
time (``time.thread_time``), as in the probe benchmarks.
"""

import functools
import itertools
import time

import pytest
import torch

from robustgrad import RobustOptimizer
from robustgrad.grad_sample import GroupGradients, SampleGroups
from common import Actor, interleaved_benchmark, warm_benchmark

BATCH, BLOCKS = 64, 8
MINIBATCHES, PHASE_STEPS = 32, 320

pytestmark = pytest.mark.benchmark(timer=time.thread_time)


def make(hidden):
    torch.manual_seed(0)
    actor = Actor(hidden)
    initial = [p.detach().clone() for p in actor.parameters()]
    pool = [(torch.randn(BATCH, 17), torch.randn(BATCH, 6), torch.randn(BATCH) - 5, torch.randn(BATCH))
            for _ in range(MINIBATCHES)]
    calls = itertools.count()

    def loss():
        k = next(calls)
        if k % PHASE_STEPS == PHASE_STEPS - 1:  # a new policy phase: back to the initial actor
            with torch.no_grad():
                for p, p0 in zip(actor.parameters(), initial):
                    p.copy_(p0)
        obs, action, old_logp, adv = pool[k % MINIBATCHES]
        return -(actor(obs, action) - old_logp).exp() * adv

    return actor, list(actor.parameters()), loss


def test_block_grads_baseline_forward_backward(benchmark, hidden):
    benchmark.group = f"block gradients H={hidden}"
    _, params, loss = make(hidden)
    warm_benchmark(benchmark, lambda: torch.autograd.grad(loss().mean(), params))


def _engine(benchmark, hidden, with_modules=False, **options):
    benchmark.group = f"block gradients H={hidden}"
    actor, params, loss = make(hidden)
    engine = GroupGradients(params, modules=actor if with_modules else None, **options)
    groups = SampleGroups(BATCH, BLOCKS)
    warm_benchmark(benchmark, lambda: engine.group_gradients(loss(), groups))


def test_block_grads_robustgrad_engine(benchmark, hidden):
    """The engine as GMOMOptimizer(..., modules=actor) uses it: hooks on the actor's layers."""
    _engine(benchmark, hidden, with_modules=True)


def test_block_grads_robustgrad_engine_global_hook(benchmark, hidden):
    """Without ``modules``: one global module forward hook watches every module call."""
    _engine(benchmark, hidden)


def test_block_grads_engine_vs_forward_backward_interleaved(benchmark, hidden):
    """Block gradients (engine given the actor) / one forward+backward, timed in alternating blocks of 50."""
    benchmark.group = f"block gradients H={hidden}, interleaved"
    actor, params, loss = make(hidden)
    engine, groups = GroupGradients(params, modules=actor), SampleGroups(BATCH, BLOCKS)
    interleaved_benchmark(benchmark, lambda: engine.group_gradients(loss(), groups),
                          lambda: torch.autograd.grad(loss().mean(), params), f"block gradients / backward, H={hidden}")


def test_block_grads_anchor_batched_autograd(benchmark, hidden):
    _engine(benchmark, hidden, exact=True)


def test_block_grads_anchor_separate_backwards(benchmark, hidden):
    benchmark.group = f"block gradients H={hidden}"
    _, params, loss = make(hidden)
    blocks = torch.arange(BATCH).tensor_split(BLOCKS)

    def separate():
        per_sample = loss()
        return [torch.autograd.grad(per_sample[i].mean(), params, retain_graph=True) for i in blocks]

    warm_benchmark(benchmark, separate)


def _adam_step(hidden):
    actor, _, loss = make(hidden)
    adam = torch.optim.Adam(actor.parameters(), lr=8e-5)

    def step():
        adam.zero_grad()
        loss().mean().backward()
        adam.step()

    return step


def _gmom_step(hidden):
    """GMOMOptimizer as the reference PPO builds it (RobustOptimizer's Block-GMOM preset)."""
    return _robust_step(hidden, "gmom")


def test_step_baseline_adam(benchmark, hidden):
    benchmark.group = f"optimizer step H={hidden}"
    warm_benchmark(benchmark, _adam_step(hidden))


def test_step_gmom_sgd_inner(benchmark, hidden):
    benchmark.group = f"optimizer step H={hidden}"
    warm_benchmark(benchmark, _gmom_step(hidden))


def test_step_gmom_vs_adam_interleaved(benchmark, hidden):
    """The same comparison, both steps timed in alternating blocks of 50 (robust to the machine's drift)."""
    benchmark.group = f"optimizer step H={hidden}, interleaved"
    interleaved_benchmark(benchmark, _gmom_step(hidden), _adam_step(hidden), f"full GMOM step / Adam step, H={hidden}")


def _robust_step(hidden, estimator, log_std_mean=False):
    """RobustOptimizer as the reference PPO builds it (``--aggregator estimator``; with ``log_std_mean``,
    ``--log-std-aggregator mean``: the log-std in a group of its own with the plain mean)."""
    actor, _, loss = make(hidden)
    groups = [{"params": actor.parameters()}]
    if log_std_mean:
        groups = [{"params": actor.mean.parameters()}, {"params": [actor.logstd], "estimator": "mean"}]
    opt = RobustOptimizer(torch.optim.Adam(groups, lr=8e-5), estimator=estimator, num_blocks=BLOCKS,
                          inner=functools.partial(torch.optim.SGD, lr=1.0), max_iter=100, modules=actor)

    def step():
        opt.zero_grad()
        opt.backward(loss())
        opt.step()

    return step


ESTIMATOR_STEPS = [("mean", False), ("gmom", True), ("coordinate-median", False), ("trimmed-mean", False),
                   ("clipped-mean", False)]


@pytest.mark.parametrize("estimator,log_std_mean", ESTIMATOR_STEPS,
                         ids=[f"{e}{'-logstd-mean' if m else ''}" for e, m in ESTIMATOR_STEPS])
def test_step_estimator_vs_adam_interleaved(benchmark, hidden, estimator, log_std_mean):
    """Each estimator's full step / a plain Adam step, in alternating blocks of 50."""
    benchmark.group = f"estimator step H={hidden}, interleaved"
    label = f"{estimator}{' (log-std mean)' if log_std_mean else ''} step / Adam step, H={hidden}"
    interleaved_benchmark(benchmark, _robust_step(hidden, estimator, log_std_mean), _adam_step(hidden), label)
