"""Tests of torch_gpis.control.touch_targets: candidates, variance scores, reachability."""

from __future__ import annotations

import pytest
import torch

from torch_gpis import GPIS, Robot, SquaredExponential
from torch_gpis.control.touch_targets import fibonacci_sphere, project_to_surface, touch_targets
from torch_gpis.errors import InputDataError, ShapeError

R = 0.05
SLOPE = 20.0


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


def _gp(centers: list[tuple[float, float, float]], side: float | None, dtype=torch.float64):
    """A GP of balls (radius R) at ``centers`` `(B,)`, seen where ``u_x > side`` (all if None)."""
    u = fibonacci_sphere(200, dtype=dtype)
    if side is not None:
        u = u[u[:, 0] > side]
    c = torch.tensor(centers, dtype=dtype)
    pts = c[:, None] + R * u
    gp = GPIS(SquaredExponential(0.04), prior_mean=1.0)
    nrm = u.expand_as(pts).contiguous()
    noise = 1.0 if dtype == torch.float64 else 100.0  # float32 needs a better conditioned Gram
    post = gp.condition(pts, nrm, point_noise=1e-6 * noise, normal_noise=1e-4 * noise,
                        normal_scale=SLOPE)  # fmt: skip
    return post, c


def test_projection_lands_on_the_mean_zero_level():
    post, c = _gp([(0.55, 0.0, 0.1)], None)
    start = c[:, None] + 0.08 * fibonacci_sphere(50, dtype=torch.float64)
    x, dist, n = project_to_surface(post, start[None][0:1].reshape(1, -1, 3), steps=10)
    assert bool((dist < 1e-6).all())
    assert post.mean(x).abs().max() < 1e-4
    # a fully seen ball: the zero level is the ball, the normals are radial
    r = (x - c[:, None]).norm(dim=-1)
    torch.testing.assert_close(r, torch.full_like(r, R), atol=2e-3, rtol=0)
    radial = (x - c[:, None]) / r[..., None]
    assert ((n * radial).sum(-1) > 0.99).all()


def test_the_unseen_side_of_a_one_sided_view_is_chosen(robot):
    # The camera saw the +x side; the robot (at the origin) faces the unseen -x side.
    post, c = _gp([(0.55, 0.0, 0.1)], side=0.2)
    tt = touch_targets(post, robot, robot.home(1), c, torch.tensor([0.08], dtype=torch.float64),
                       k=4, slope=torch.tensor([SLOPE], dtype=torch.float64))  # fmt: skip
    assert tt.points.shape == (1, 4, 3) and tt.normals.shape == (1, 4, 3)
    assert tt.valid.all()
    # scores are the posterior variance at the targets over slope^2, in descending order
    torch.testing.assert_close(tt.scores, post.variance(tt.points) / SLOPE**2)
    assert bool((tt.scores[:, :-1] >= tt.scores[:, 1:]).all())
    # the best one is the highest-variance reachable candidate, and it is on the unseen side
    assert tt.scores[0, 0] == tt.candidate_scores[tt.reachable].max()
    assert bool((tt.normals[0, :, 0] < -0.5).all())
    seen_side = tt.candidates[0, :, 0] > c[0, 0] + 0.02
    assert tt.candidate_scores[0, seen_side].max() < 0.1 * tt.scores[0, 0]
    # on the estimated surface, unit outward normals, targets apart
    f, g = post.mean_and_grad(tt.points)
    assert (f.abs() / g.norm(dim=-1)).max() < 1e-3
    torch.testing.assert_close(tt.normals, g / g.norm(dim=-1, keepdim=True))
    d = torch.cdist(tt.points[0], tt.points[0]) + torch.eye(4, dtype=torch.float64)
    assert d.min() >= 0.02


def test_unreachable_candidates_are_filtered(robot):
    # Member 0 on the table region; member 1 1.5 m away, beyond the arm's reach.
    post, c = _gp([(0.55, 0.0, 0.1), (1.5, 0.0, 0.1)], None)
    rad = torch.full((2,), 0.08, dtype=torch.float64)
    tt = touch_targets(post, robot, robot.home(2), c, rad, k=3, table_height=0.08)
    assert tt.valid[0].all() and not tt.valid[1].any()
    assert not tt.reachable[1].any() and tt.reachable[0].any()
    assert (tt.points[1] == 0).all() and (tt.scores[1] == 0).all()
    # the far member's candidates did land on its surface: only the workspace filtered them
    far = (tt.candidates[1] - c[1]).norm(dim=-1)
    assert ((far - R).abs() < 2e-3).float().mean() > 0.9
    # the table at 8 cm cuts the ball: nothing below the clearance, nothing pointing down
    assert tt.candidates[0][tt.reachable[0]][:, 2].min() >= 0.09
    low = tt.candidates[0, :, 2] < 0.09
    assert low.any() and not tt.reachable[0, low].any()


def test_the_free_side_filters_a_touch_between_two_objects(robot):
    # Two balls 2 cm apart in one estimate: a touch on the facing side of one would have to
    # pass the hand through the other.
    u = fibonacci_sphere(200, dtype=torch.float64)
    a = torch.tensor([0.55, -0.06, 0.1], dtype=torch.float64)
    b = torch.tensor([0.55, 0.06, 0.1], dtype=torch.float64)
    pts = torch.cat([a + R * u, b + R * u])[None]
    nrm = torch.cat([u, u])[None]
    post = GPIS(SquaredExponential(0.04), prior_mean=1.0).condition(
        pts, nrm, point_noise=1e-6, normal_noise=1e-4, normal_scale=SLOPE
    )
    c = torch.tensor([[0.55, 0.0, 0.1]], dtype=torch.float64)
    # Candidates from a small sphere in the gap land on the facing sides ...
    gap = touch_targets(post, robot, robot.home(1), c, torch.tensor([0.03], dtype=torch.float64))
    x, n = gap.candidates[0], project_to_surface(post, gap.candidates, steps=0)[2][0]
    facing = (x[:, 1].abs() < 0.02) & (n[:, 1].abs() > 0.97)  # straight at the other ball
    assert facing.sum() >= 5
    assert not gap.reachable[0, facing].any()
    # ... from a large one on the outsides: the tops are free and reachable.
    out = touch_targets(post, robot, robot.home(1), c, torch.tensor([0.13], dtype=torch.float64))
    n = project_to_surface(post, out.candidates, steps=0)[2][0]
    x = out.candidates[0]
    on_ball = torch.minimum((x - a).norm(dim=-1), (x - b).norm(dim=-1)) < R + 0.003
    top = (n[:, 2] > 0.9) & on_ball
    assert top.sum() >= 2 and out.reachable[0, top].all()


def test_float32_and_bad_input(robot):
    post, c = _gp([(0.55, 0.0, 0.1)], side=0.2, dtype=torch.float32)
    q = robot.home(1).float()
    tt = touch_targets(post, robot, q, c, torch.tensor([0.08]), k=2)
    assert tt.points.dtype == torch.float32 and tt.valid.all()
    assert bool((tt.normals[0, :, 0] < -0.5).all())
    with pytest.raises(InputDataError, match="`k`"):
        touch_targets(post, robot, q, c, torch.tensor([0.08]), k=0)
    with pytest.raises(ShapeError, match="`q`"):
        touch_targets(post, robot, robot.home(2).float(), c, torch.tensor([0.08]))
    with pytest.raises(InputDataError, match="`radius`"):
        touch_targets(post, robot, q, c, torch.tensor([-1.0]))


def test_the_random_policy_draws_reachable_surface_targets(robot):
    post, c = _gp([(0.55, 0.0, 0.1)], side=0.2)
    rad, slope = (
        torch.tensor([0.08], dtype=torch.float64),
        torch.tensor([SLOPE], dtype=torch.float64),
    )
    q = robot.home(1)
    best = touch_targets(post, robot, q, c, rad, k=4, slope=slope)

    def drawn(seed):
        g = torch.Generator().manual_seed(seed)
        return touch_targets(post, robot, q, c, rad, k=4, slope=slope, policy="random",
                             generator=g)  # fmt: skip

    a, b, other = drawn(3), drawn(3), drawn(4)
    assert a.valid.all()
    torch.testing.assert_close(a.points, b.points, rtol=0, atol=0)  # deterministic for a seed
    assert not torch.equal(a.points, other.points)
    # the same candidates and filters as the variance policy; only the choice differs
    torch.testing.assert_close(a.candidates, best.candidates, rtol=0, atol=0)
    assert torch.equal(a.reachable, best.reachable)
    kept = a.candidates[0][a.reachable[0]]
    assert (torch.cdist(a.points[0], kept).min(-1).values == 0).all()  # each one a kept one
    assert not torch.equal(a.points, best.points)
    # their scores are still the variances there (not in descending order)
    torch.testing.assert_close(a.scores, post.variance(a.points) / SLOPE**2)
    assert a.scores.sum() < best.scores.sum()
    d = torch.cdist(a.points[0], a.points[0]) + torch.eye(4, dtype=torch.float64)
    assert d.min() >= 0.02
    # one generator per member; a None member draws nothing and is ordered by score
    g = torch.Generator().manual_seed(3)
    per = touch_targets(post, robot, q, c, rad, k=4, slope=slope, policy="random", generator=[g])
    torch.testing.assert_close(per.points, a.points, rtol=0, atol=0)
    none = touch_targets(post, robot, q, c, rad, k=4, slope=slope, policy="random",
                         generator=[None])  # fmt: skip
    torch.testing.assert_close(none.points, best.points, rtol=0, atol=0)
    with pytest.raises(InputDataError, match="`policy`"):
        touch_targets(post, robot, q, c, rad, policy="greedy")
    with pytest.raises(InputDataError, match="`generator`"):
        touch_targets(post, robot, q, c, rad, policy="random", generator=[g, g])


def _surface_variance_after(post, x, on, target, noise):
    """Mean variance at ``x[on]`` `(1, M, 3)` after a value-zero observation at ``target``."""
    after = post.update(target.reshape(1, 1, 3), point_noise=noise)
    return after.variance(x)[on]


def test_the_integrated_policy_scores_the_variance_a_touch_removes(robot):
    post, c = _gp([(0.55, 0.0, 0.1)], side=0.2)
    rad = torch.tensor([0.08], dtype=torch.float64)
    slope = torch.tensor([SLOPE], dtype=torch.float64)
    q, std = robot.home(1), 0.004
    tt = touch_targets(post, robot, q, c, rad, k=3, slope=slope, policy="integrated",
                       point_std=std)  # fmt: skip
    best = touch_targets(post, robot, q, c, rad, k=3, slope=slope)
    assert tt.valid.all() and bool((tt.scores[:, :-1] >= tt.scores[:, 1:]).all())
    # same candidates and filters as the variance policy
    torch.testing.assert_close(tt.candidates, best.candidates, rtol=0, atol=0)
    assert torch.equal(tt.reachable, best.reachable)
    # the converged candidates the reduction is averaged over
    x = tt.candidates
    _, dist, _ = project_to_surface(post, x, steps=0)
    on = (dist <= 1e-3) & ((x - c[:, None]).norm(dim=-1) <= 2 * rad[:, None])
    before = post.variance(x)[on]
    noise = (SLOPE * std) ** 2
    for j in range(3):  # the score is the mean reduction a real update gives
        after = _surface_variance_after(post, x, on, tt.points[0, j], noise)
        torch.testing.assert_close(tt.scores[0, j], (before - after).mean() / SLOPE**2,
                                   rtol=1e-6, atol=1e-12)  # fmt: skip
    # it removes more of the surface's variance than the most uncertain point does
    by_var = _surface_variance_after(post, x, on, best.points[0, 0], noise).mean()
    by_int = _surface_variance_after(post, x, on, tt.points[0, 0], noise).mean()
    assert by_int <= by_var
    with pytest.raises(InputDataError, match="`point_std`"):
        touch_targets(post, robot, q, c, rad, policy="integrated", point_std=0.0)


def test_the_integrated_policy_needs_a_covariance(robot):
    from torch_gpis.shapes import Sphere

    c = torch.tensor([[0.55, 0.0, 0.1]], dtype=torch.float64)
    ball = Sphere(c, torch.tensor([R], dtype=torch.float64))
    with pytest.raises(InputDataError, match="covariance"):
        touch_targets(ball, robot, robot.home(1), c, torch.tensor([0.08], dtype=torch.float64),
                      policy="integrated")  # fmt: skip


def test_facing_keeps_only_what_the_pad_can_touch_before_the_choice(robot):
    # A fully seen ball: its top has the highest variance, which a pad facing +x cannot touch.
    post, c = _gp([(0.55, 0.0, 0.1)], side=0.2)
    rad = torch.tensor([0.08], dtype=torch.float64)
    slope = torch.tensor([SLOPE], dtype=torch.float64)
    q = robot.home(1)
    pad = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    free = touch_targets(post, robot, q, c, rad, k=8, slope=slope)
    faced = touch_targets(post, robot, q, c, rad, k=8, slope=slope, facing=pad)
    kept = faced.candidates[0][faced.reachable[0]]
    n = project_to_surface(post, kept[None], steps=0)[2][0]
    assert kept.shape[0] > 0 and bool((n @ pad[0] <= -0.5).all())
    # the candidates the pad faces, a subset of the unfiltered ones
    assert bool((faced.reachable <= free.reachable).all())
    assert faced.reachable.sum() < free.reachable.sum()
    # the best of them is chosen
    ok = faced.valid[0]
    assert ok.all() and bool((faced.normals[0] @ pad[0] <= -0.5).all())
    assert faced.scores[0, 0] == faced.candidate_scores[faced.reachable].max()
    with pytest.raises(ShapeError, match="`facing`"):
        touch_targets(post, robot, q, c, rad, facing=pad[0])
