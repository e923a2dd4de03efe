"""Gradients of groups of samples from one backward: the engine behind GMOM and the probe.

Block-GMOM (Sec. 5, Alg. 1) needs the gradient of every block-mean loss; the tail probe (Sec. 3,
App. E) needs the gradient of every single sample. Both are "gradients of groups of samples":
`b` contiguous blocks for GMOM, `N` groups of one for the probe.

Fast path. A forward hook leaves the input `a` of each call of a known layer on the autograd
node of its output (an `nn.Linear` of a model given as `modules` needs no hook: its `addmm` node
already saved `a` for the weight gradient); a walk of the loss's graph finds these records, and ONE backward of
`sum_n l_n` with the layers' outputs as its inputs returns their gradients `delta`. For a
Linear layer the gradient of group `g` is

$$
\\nabla_W \\frac{1}{|B_g|}\\sum_{n \\in B_g} \\ell_n = \\frac{1}{|B_g|}\\sum_{n \\in B_g} \\delta_n a_n^\\top ,
$$

one batched matmul over groups: the same FLOPs as the ordinary weight gradient, which that
backward does not compute (it asks for the layers' outputs, not their parameters).
Per-sample squared norms even skip the matmul: `|g_n|^2 = |a_n|^2 |delta_n|^2`. The records hang
on the autograd graph and are freed with it; with `retain_graph=True` the same forward can be
measured again and then backpropagated by its owner.

Broadcast path. A parameter that no layer owns, such as a state-independent log-std, usually meets
the batch through an `expand` (`log_std.expand_as(mean)`, or `torch.distributions.Normal(mean,
log_std.exp())`, which broadcasts its arguments). The same walk finds such expands whose input
is the parameter itself or an elementwise function `h` of it; the same backward returns the
gradient `delta` of the expanded tensor, and sample `n`'s gradient is `h'(p) * delta_n` summed
over the expanded dimensions. A parameter that also reaches the loss another way is not taken here.

Exact path. The other parameters (a bare parameter used some other way, an unknown layer, weights
used functionally, a layer's parameter that also meets the loss outside the layer's calls: tied weights, a
decay term inside the per-sample loss) take batched autograd over their own part of the graph:
`autograd.grad(l, params, grad_outputs=M, is_grads_batched=True)` with `M[g, n] = 1/|B_g|`.

Assumption of the fast path, as for every per-sample gradient library: sample `n`'s loss depends
on sample `n`'s activations only (no train-mode BatchNorm, no batch statistics inside the loss).
A train-mode BatchNorm in the loss's graph is detected (its forward marks its output's node) and
switches to the exact path; pass `exact=True` for any other batch-mixing model. Layers see the
batch on dim 0.

New layer types plug in with `register_per_sample_grad`; `register_per_sample_sq_norm`
and `register_per_sample_gram` add shortcuts to their per-sample gradient norms and Gram
matrices (used by the probe, `robustgrad.probe`) that need no per-sample tensor.

The package, one concern per module:

- `registry`: the layer rules' tables and `register_*` decorators; the rules, one layer type per module:
  `linear`, `conv`, `layer_norm`, `embedding`.
- `groups`: `SampleGroups` (blocks, or one group per sample) and `check_per_sample_loss`.
- `graph`: the walk of a loss's graph (records of layer calls, broadcasts of bare parameters).
- `hooks`: what sees the layer calls in forwards (one global hook, or hooks on given models).
- `engine`: `GroupGradients`, whose requests (group gradients, Gram matrices, per-sample norms and
  Grams) share one pipeline: one backward, layer shortcut or rule, broadcast path, exact path.
- `grams`: `GroupGrams`, and the `LinearFactors` that GMOM's compiled path takes.

Private torch internals are used only through `robustgrad._compat`, each with a public fallback.
"""

from robustgrad.grad_sample import conv, embedding, layer_norm, linear  # noqa: F401  (they register the rules)
from robustgrad.grad_sample.engine import GroupGradients, SampleRoute
from robustgrad.grad_sample.grams import GroupGrams, LinearFactors, SampleSums
from robustgrad.grad_sample.groups import SampleGroups, check_per_sample_loss
from robustgrad.grad_sample.registry import (
    GRAD_SAMPLERS,
    GRAM_SAMPLERS,
    SQ_NORM_SAMPLERS,
    register_per_sample_grad,
    register_per_sample_gram,
    register_per_sample_sq_norm,
)

__all__ = [
    "check_per_sample_loss",
    "SampleGroups",
    "GroupGradients",
    "GroupGrams",
    "LinearFactors",
    "SampleSums",
    "SampleRoute",
    "register_per_sample_grad",
    "register_per_sample_sq_norm",
    "register_per_sample_gram",
    "GRAD_SAMPLERS",
    "SQ_NORM_SAMPLERS",
    "GRAM_SAMPLERS",
]
