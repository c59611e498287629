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
