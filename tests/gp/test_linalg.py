import pytest
import torch

from tests.helpers import TOL, randn
from torch_gpis.errors import NotPSDError, NumericalWarning
from torch_gpis.gp.linalg import BlockCholesky, robust_cholesky, solve_lower


def spd(n, seed, batch=()):
    A = randn(*batch, n, n, seed=seed)
    return A @ A.mT / n + torch.eye(n, dtype=A.dtype)


def blocked(A, sizes):
    """BlockCholesky of A built block row by block row, as Posterior.update does."""
    n0 = sizes[0]
    chol = BlockCholesky([torch.linalg.cholesky(A[..., :n0, :n0])])
    for k in sizes[1:]:
        o = chol.n
        L21 = chol.solve(A[..., :o, o : o + k]).mT
        L22 = torch.linalg.cholesky(A[..., o : o + k, o : o + k] - L21 @ L21.mT)
        chol = chol.extend(torch.cat([L21, L22], -1))
    return chol


@pytest.mark.parametrize("batch", [(), (3,)])
def test_block_cholesky_solves_equal_dense(batch):
    A = spd(12, 0, batch)
    chol = blocked(A, [5, 4, 1, 2])
    L = torch.linalg.cholesky(A)
    tol = TOL[torch.float64]
    torch.testing.assert_close(chol.dense(), L, **tol)
    B = randn(*batch, 12, 3, seed=1)
    torch.testing.assert_close(
        chol.solve(B), torch.linalg.solve_triangular(L, B, upper=False), **tol
    )
    torch.testing.assert_close(
        chol.solve_t(B), torch.linalg.solve_triangular(L.mT, B, upper=True), **tol
    )
    K = randn(*batch, 7, 12, seed=2)
    torch.testing.assert_close(chol.solve_rows(K), chol.solve(K.mT).mT, **tol)
    b = randn(*batch, 12, seed=3)
    torch.testing.assert_close(chol.cholesky_solve(b), torch.linalg.solve(A, b), **tol)
    torch.testing.assert_close(chol.logdet_half(), 0.5 * torch.logdet(A), **tol)


def test_solve_lower_single_rhs_padding():
    L = torch.linalg.cholesky(spd(20, 4))
    b = randn(20, 1, seed=5)
    torch.testing.assert_close(solve_lower(L, b), torch.linalg.solve_triangular(L, b, upper=False))
    torch.testing.assert_close(
        solve_lower(L, b, transpose=True), torch.linalg.solve_triangular(L.mT, b, upper=True)
    )


def test_robust_cholesky_jitters_only_failing_members():
    good = spd(4, 6)
    bad = torch.ones(4, 4, dtype=torch.float64)  # rank one
    A = torch.stack([good, bad])
    with pytest.warns(NumericalWarning, match="1 batch member"):
        L = robust_cholesky(A)
    torch.testing.assert_close(L[0], torch.linalg.cholesky(good), rtol=0, atol=0)
    assert torch.isfinite(L[1]).all()
    rec = L[1] @ L[1].mT
    torch.testing.assert_close(rec, bad, atol=1e-3, rtol=0)


def test_robust_cholesky_in_place_equals_out_of_place():
    A = spd(6, 7, (3,))
    A = 0.5 * (A + A.mT)  # exactly symmetric, as the in-place path requires
    ref = torch.linalg.cholesky(A)
    work = A.clone()
    L = robust_cholesky(work, remake=lambda: pytest.fail("no member needs jitter"))
    torch.testing.assert_close(L, ref, rtol=0, atol=0)
    assert L.data_ptr() == work.data_ptr()  # the factor took the matrix's memory
    # a member that needs jitter: A is built again and the result is the out-of-place one
    bad = torch.ones(4, 4, dtype=torch.float64)
    B = torch.stack([spd(4, 6), bad])
    with pytest.warns(NumericalWarning, match="1 batch member"):
        want = robust_cholesky(B)
    calls = []

    def remake():
        calls.append(1)
        return B.clone()

    with pytest.warns(NumericalWarning, match="1 batch member"):
        got = robust_cholesky(B.clone(), remake=remake)
    assert calls == [1]
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    # under autograd the matrix is left alone
    C = A.clone().requires_grad_(True)
    L = robust_cholesky(C, remake=lambda: pytest.fail("not factored in place"))
    torch.testing.assert_close(C.detach(), A, rtol=0, atol=0)
    torch.testing.assert_close(L.detach(), ref, rtol=0, atol=0)


def test_robust_cholesky_gives_up_on_indefinite():
    A = -torch.eye(3, dtype=torch.float64)
    with pytest.warns(NumericalWarning), pytest.raises(NotPSDError, match="not positive definite"):
        robust_cholesky(A, max_tries=3)
