"""scripts/bench_poisson.py: the --kernel and --fit-points variants reach fit_shape."""

from __future__ import annotations

import pytest
import torch

from tests.helpers import gen, load_script
from torch_gpis.gp.estimator import FIT_SHAPE_DEFAULTS, estimate_shape, fit_shape
from torch_gpis.gp.kernels import SquaredExponential, TwoScaleMatern52


def test_fit_options_name_a_kernel_and_a_subset_that_fit_shape_takes():
    mod = load_script("bench_poisson")
    assert mod.fit_options(None, None) == {}
    opts = mod.fit_options("SquaredExponential", 24)
    assert opts == {"kernel_class": SquaredExponential, "fit_points": 24}
    u = torch.randn(40, 3, generator=gen(2), dtype=torch.float64)
    p = u / u.norm(dim=-1, keepdim=True)
    q = torch.randn(6, 3, generator=gen(3), dtype=torch.float64)
    post = fit_shape(p, p, steps=3, **opts)
    assert type(post.kernel) is SquaredExponential
    ref = estimate_shape(p, p, steps=3, **{**FIT_SHAPE_DEFAULTS[True], **opts}).posterior
    assert torch.equal(post.mean(q), ref.mean(q))
    assert type(fit_shape(p, p, steps=3, **mod.fit_options(None, 24)).kernel) is TwoScaleMatern52
    for kernel, n in (("NoSuchKernel", None), ("Constraint", None), (None, 0)):
        with pytest.raises(SystemExit, match="--kernel|--fit-points"):
            mod.fit_options(kernel, n)
