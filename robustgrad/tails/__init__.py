"""Heavy-tail statistics of gradient samples (Garg et al., 2021, Sec. 2.1 and App. B).

Pure functions on tensors: kurtosis, the alpha-index of Mohammadi et al. (2015), the Anderson-Darling
statistic and the random-projection Gaussianity test of Panigrahi et al. (2019), plus the Hill estimator.

Conventions shared by every function here:

* **Input.** A `torch.Tensor` or a `numpy.ndarray` of a floating dtype (float16, bfloat16, float32,
  float64). Integer, bool and complex inputs raise `TypeError`: cast them yourself (`x.double()`), so
  that a tensor of counts or labels is never mistaken for a sample. Empty and 0-dim inputs, NaN and Inf
  raise `ValueError`.
* **Arithmetic.** Everything is computed in float64 on the input's device; tensor results are float64 on
  that device (numpy input gives CPU tensors). `gaussian_fraction` returns a Python `float`.
* **Degenerate samples.** A sample that is constant along the reduced dimension has no defined kurtosis,
  alpha-index or A² (0/0): it raises `ValueError` rather than returning NaN.
* **Sample size.** Each estimator states its smallest N; smaller samples raise `ValueError`.

One concern per module: `moments` (kurtosis), `tail_index`
(alpha-index, Hill), `gaussianity` (Anderson-Darling, Gaussian fraction); the input checks
they share are `_inputs`.
"""

from robustgrad.tails.gaussianity import (
    anderson_darling,
    anderson_darling_critical,
    gaussian_fraction,
    gaussian_fraction_gram,
)
from robustgrad.tails.moments import kurtosis
from robustgrad.tails.tail_index import alpha_index, hill

__all__ = [
    "kurtosis",
    "alpha_index",
    "anderson_darling",
    "anderson_darling_critical",
    "gaussian_fraction",
    "gaussian_fraction_gram",
    "hill",
]
