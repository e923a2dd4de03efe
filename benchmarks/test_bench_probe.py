"""Cost of the gradient-tail probe on the PPO actor (issue targets, H = 64, batch 64, one thread:
norm statistics <= 2x one ordinary forward+backward of the mean loss, the full report with 100
projections <= 4x). Every timed call includes the forward.

Anchors for per-sample gradients alone: torch.func ``vmap(grad)`` (5.0x at H = 64 when the
project was designed, on this machine kind; BackPACK 4.6x and Opacus 6.8x there, neither installed here and neither handles the bare
log-std), batched autograd over the whole graph (the probe's general path) and a loop of 64 backwards.

Times are the CPU time of the benchmarking thread (``time.thread_time``): torch runs on that one
thread, and on a shared machine this leaves out the time other processes hold the core.

    pytest benchmarks/test_bench_probe.py --benchmark-only
"""

import time

import pytest
import torch
from torch.func import functional_call, grad, vmap

from robustgrad import GradientTailProbe
from common import Actor, interleaved_benchmark, warm_benchmark

BATCH = 64

pytestmark = pytest.mark.benchmark(timer=time.thread_time)


def make(hidden):
    torch.manual_seed(0)
    actor = Actor(hidden)
    batch = torch.randn(BATCH, 17), torch.randn(BATCH, 6), torch.randn(BATCH) - 5, torch.randn(BATCH)

    def loss():
        """Per-sample PPO-NoClip actor loss and the likelihood ratios."""
        obs, action, old_logp, adv = batch
        ratio = (actor(obs, action) - old_logp).exp()
        return -ratio * adv, ratio

    return actor, batch, loss


def test_probe_baseline_forward_backward(benchmark, hidden):
    benchmark.group = f"probe H={hidden}"
    actor, _, loss = make(hidden)
    params = list(actor.parameters())
    warm_benchmark(benchmark, lambda: torch.autograd.grad(loss()[0].mean(), params))


def _measuring(hidden, full, with_scalars, probed=None):
    """One probe report on the batch, as a function to time."""
    actor, batch, loss = make(hidden)
    probe = GradientTailProbe(actor if probed is None else probed(actor), full=full)
    adv = batch[3]

    def run():
        per_sample, ratio = loss()
        report = probe.measure(per_sample, scalars={"advantage": adv, "ratio": ratio.detach()} if with_scalars else None)
        probe.history.clear()
        return report

    return run


def _measure(benchmark, hidden, full, with_scalars, probed=None):
    benchmark.group = f"probe H={hidden}"
    report = warm_benchmark(benchmark, _measuring(hidden, full, with_scalars, probed))
    assert report.kurtosis is not None and (report.gaussian_fraction is not None) == full


@pytest.mark.parametrize("full", [False, True], ids=["norms", "full"])
def test_probe_vs_forward_backward_interleaved(benchmark, hidden, full):
    """The probe (norm statistics, or the full report) / one forward+backward, timed in alternating blocks of 50."""
    benchmark.group = f"probe H={hidden}, interleaved"
    actor, _, loss = make(hidden)
    params = list(actor.parameters())
    interleaved_benchmark(benchmark, _measuring(hidden, full, with_scalars=False),
                          lambda: torch.autograd.grad(loss()[0].mean(), params),
                          f"probe {'full report' if full else 'norms'} / backward, H={hidden}")


def test_probe_norm_statistics(benchmark, hidden):
    _measure(benchmark, hidden, full=False, with_scalars=False)


def test_probe_norm_statistics_with_advantage_and_ratio(benchmark, hidden):
    _measure(benchmark, hidden, full=False, with_scalars=True)


def test_probe_norm_statistics_of_the_linear_layers_only(benchmark, hidden):
    """Without the bare log-std: Linear layers only."""
    _measure(benchmark, hidden, full=False, with_scalars=False, probed=lambda actor: actor.mean)


def test_probe_full_report_100_projections(benchmark, hidden):
    _measure(benchmark, hidden, full=True, with_scalars=False)


def test_probe_full_report_100_projections_with_advantage_and_ratio(benchmark, hidden):
    _measure(benchmark, hidden, full=True, with_scalars=True)


def test_probe_anchor_torch_func_vmap_grad(benchmark, hidden):
    benchmark.group = f"probe H={hidden}"
    actor, batch, _ = make(hidden)
    params = {k: v.detach() for k, v in actor.named_parameters()}

    def sample_loss(p, obs, action, old_logp, adv):
        log_prob = functional_call(actor, p, (obs[None], action[None]))
        return (-(log_prob - old_logp).exp() * adv).sum()

    per_sample_grads = vmap(grad(sample_loss), in_dims=(None, 0, 0, 0, 0))
    warm_benchmark(benchmark, lambda: per_sample_grads(params, *batch))


def test_probe_anchor_general_path_batched_autograd(benchmark, hidden):
    benchmark.group = f"probe H={hidden}"
    actor, _, loss = make(hidden)
    probe = GradientTailProbe(actor, exact=True, full=False)

    def run():
        probe.measure(loss()[0])
        probe.history.clear()

    warm_benchmark(benchmark, run)


def test_probe_anchor_loop_of_per_sample_backwards(benchmark, hidden):
    benchmark.group = f"probe H={hidden}"
    actor, _, loss = make(hidden)
    params = list(actor.parameters())

    def run():
        per_sample = loss()[0]
        return [torch.autograd.grad(per_sample[i], params, retain_graph=True) for i in range(BATCH)]

    warm_benchmark(benchmark, run)
