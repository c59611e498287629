"""Shared test helpers: tolerance table, seeded generators, derivative references."""

from __future__ import annotations

import functools
import importlib.util
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

import pytest
import torch

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"

# One table of tolerances per dtype (float32 checks are looser by design, see the docs).
TOL = {
    torch.float64: {"atol": 1e-9, "rtol": 1e-7},
    torch.float32: {"atol": 1e-4, "rtol": 1e-4},
}

DTYPES = (torch.float64, torch.float32)
BATCH_SHAPES = ((), (2,), (2, 3))


def gen(seed: int = 0) -> torch.Generator:
    """A seeded CPU generator so every test is reproducible."""
    return torch.Generator().manual_seed(seed)


def randn(*shape, seed: int = 0, dtype=torch.float64) -> torch.Tensor:
    """Seeded standard normal tensor."""
    return torch.randn(*shape, generator=gen(seed), dtype=dtype)


def autograd_grad_hess(fn, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Value, gradient and Hessian of a pointwise scalar field by autograd.

    ``fn`` maps `(..., M, d)` to `(..., M)` and must act independently on each point, so the
    gradient of ``fn(x).sum()`` is the per-point gradient.

    Returns:
        ``f`` `(..., M)`, ``g`` `(..., M, d)`, ``H`` `(..., M, d, d)`.
    """
    x = x.detach().clone().requires_grad_(True)
    f = fn(x)
    (g,) = torch.autograd.grad(f.sum(), x, create_graph=True)
    rows = []
    for a in range(x.shape[-1]):
        (h,) = torch.autograd.grad(g[..., a].sum(), x, retain_graph=True)
        rows.append(h)
    return f.detach(), g.detach(), torch.stack(rows, dim=-2)


def dense_posterior(kernel, prior_mean, x, normals, sv2, Sg, xq, values=None, normal_scale=1.0):
    """Straightforward GP-with-gradients reference for one object (no batch, no masks).

    Builds the joint covariance element by element with torch.func derivatives of the scalar
    kernel, solves with ``torch.linalg.solve`` and returns mean, grad and variance at ``xq``.

    Args:
        kernel: Kernel callable on ``(M, d), (N, d)``.
        prior_mean: Float bias.
        x: `(N, d)` points; normals `(N, d)` or None (then no gradient observations).
        sv2: `(N,)` value noise; Sg: `(N, d, d)` gradient noise.
        xq: `(M, d)` queries.

    Returns:
        mean `(M,)`, grad `(M, d)`, variance `(M,)`, log marginal likelihood (scalar).
    """
    from torch.func import grad, jacfwd

    k = lambda a, b: kernel(a[None], b[None])[0, 0]  # noqa: E731
    N, d = x.shape
    obs = [("v", i, None) for i in range(N)]
    if normals is not None:
        obs += [("g", i, a) for i in range(N) for a in range(d)]

    def cov(o1, o2):
        (k1, i, a), (k2, j, b) = o1, o2
        if k1 == "v" and k2 == "v":
            return k(x[i], x[j])
        if k1 == "v":
            return grad(k, 1)(x[i], x[j])[b]
        if k2 == "v":
            return grad(k, 0)(x[i], x[j])[a]
        return jacfwd(grad(k, 0), 1)(x[i], x[j])[a, b]

    n = len(obs)
    K = torch.stack([torch.stack([cov(o1, o2) for o2 in obs]) for o1 in obs])
    noise = torch.zeros(n, n, dtype=x.dtype)
    noise[:N, :N] = torch.diag(sv2)
    for i in range(N if normals is not None else 0):
        s = N + i * d
        noise[s : s + d, s : s + d] = Sg[i]
    K = K + noise
    yv = torch.zeros(N, dtype=x.dtype) if values is None else values
    y = yv - prior_mean
    if normals is not None:
        y = torch.cat([y, (normal_scale * normals).flatten()])
    alpha = torch.linalg.solve(K, y)

    def kstar(q):
        return torch.stack([_kq(q, o) for o in obs])

    def _kq(q, o):
        kind, j, b = o
        if kind == "v":
            return k(q, x[j])
        return grad(k, 1)(q, x[j])[b]

    def mean_fn(q):
        return prior_mean + kstar(q) @ alpha

    means = torch.stack([mean_fn(q) for q in xq])
    grads = torch.stack([grad(mean_fn)(q) for q in xq])
    ks = torch.stack([kstar(q) for q in xq])  # (M, n)
    var = torch.stack([k(q, q) for q in xq]) - (ks * torch.linalg.solve(K, ks.T).T).sum(-1)
    lml = torch.distributions.MultivariateNormal(torch.zeros(n, dtype=x.dtype), K).log_prob(y)
    return means, grads, var, lml


def unit(v: torch.Tensor) -> torch.Tensor:
    """Normalise the last dimension."""
    return v / v.norm(dim=-1, keepdim=True)


def fibonacci_sphere(n: int, dtype=torch.float64) -> torch.Tensor:
    """`(n, 3)` nearly uniform unit vectors."""
    i = torch.arange(n, dtype=dtype) + 0.5
    phi = torch.acos(1 - 2 * i / n)
    theta = torch.pi * (1 + 5**0.5) * i
    return torch.stack(
        [torch.cos(theta) * torch.sin(phi), torch.sin(theta) * torch.sin(phi), torch.cos(phi)], -1
    )


def box_obj(path: Path, size=(0.04, 0.06, 0.08), offset=(0.3, -0.2, 0.25)) -> Path:
    """Write a box mesh ``size`` (metres) whose corner lies at ``offset`` from the file's origin.

    pybullet_data's ``toys/*.obj`` lie that far from their origins too.
    """
    verts = [[o + s * c for o, s, c in zip(offset, size, (x, y, z), strict=True)]
             for x in (0, 1) for y in (0, 1) for z in (0, 1)]  # fmt: skip
    faces = [(1, 3, 4, 2), (5, 6, 8, 7), (1, 2, 6, 5), (3, 7, 8, 4), (1, 5, 7, 3), (2, 4, 8, 6)]
    path.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in verts)
                    + "".join("f " + " ".join(map(str, f)) + "\n" for f in faces))  # fmt: skip
    return path


def load_script(name: str) -> ModuleType:
    """The module of ``scripts/<name>.py`` (scripts are not a package)."""
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@contextmanager
def plain_camera_estimate() -> Iterator[None]:
    """Episodes with the camera GP as it was before it used the free space around the object.

    For scenario tests whose placement was found for that estimate's geometry (a first look
    whose best targets lie on a top, a reach that bumps a box): they test a mechanism of the
    episodes, not the estimate, and keep their scene (``camera_estimate(carve=False,
    footprint=False)``).
    """
    from torch_gpis.sim import camera_gp, episode

    plain = functools.partial(camera_gp.camera_estimate, carve=False, footprint=False)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(episode, "camera_estimate", plain)
        yield
