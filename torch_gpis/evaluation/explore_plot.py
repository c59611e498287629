"""A picture of a ``camera+explore`` episode's estimate before and after its touches.

From the episode's recorded arrays (``record_data``) the GP is rebuilt after the first look and
after all exploratory touches (:func:`~torch_gpis.evaluation.episode_gp.explore_prefix`). Each is
drawn as two slices through the estimate's centre, horizontal (``z`` at the centre) and
vertical (``y`` at the centre): the posterior standard deviation of ``f`` as a colour map and
the posterior mean's zero contour (the estimated surface) as a line. The touch targets are
marked before (circles); after, the contacts as dots and the misses (free space) as crosses,
projected onto the slice. When the look after exploring found the object moved and the reach
took that look's estimate instead (``explore["replaced"]``), the picture says so in its title:
the estimate drawn "after" is then not the one the robot grasped with.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from torch_gpis._optional import pyplot
from torch_gpis.evaluation.episode_gp import episode_posterior, explore_prefix

__all__ = ["caption", "plot_exploration"]


def _slice(post, center: np.ndarray, half: float, axes: tuple[int, int], n: int):
    """Mean and standard deviation `(n, n)` on the plane through ``center`` spanned by ``axes``."""
    u = np.linspace(-half, half, n)
    a, b = np.meshgrid(center[axes[0]] + u, center[axes[1]] + u, indexing="xy")
    pts = np.tile(center, (n * n, 1))
    pts[:, axes[0]], pts[:, axes[1]] = a.ravel(), b.ravel()
    x = torch.tensor(pts, dtype=torch.float64)[None]
    with torch.no_grad():
        mean = post.mean(x)[0].reshape(n, n).numpy()
        std = post.variance(x)[0].clamp_min(0).sqrt().reshape(n, n).numpy()
    return (a, b), mean, std


def caption(explore: dict) -> str | None:
    """The picture's title: None, or why the estimate after the touches was not grasped with."""
    if not explore.get("replaced"):
        return None
    moved = explore.get("moved") or 0.0
    return (f"the look after exploring found the object {100 * moved:.1f} cm away: the reach "
            "took that look's estimate, not the one after the touches")  # fmt: skip


def plot_exploration(data: dict, explore: dict, path: str | Path, resolution: int = 60) -> Path:
    """Write the before/after slices of one episode (see the module docstring) to ``path``.

    Args:
        data: The episode's arrays (``record_data``).
        explore: Its ``Outcome.explore`` record (with ``ticks`` and ``end_tick``).
        path: The image file (PNG).
        resolution: Samples per slice side.

    Returns:
        ``path``.
    """
    plt = pyplot()
    n_touches = len(explore.get("targets", []))
    before = explore_prefix(data, explore, 0)
    after = explore_prefix(data, explore, n_touches)
    center = np.asarray(data["gp_center"], dtype=np.float64)
    half = 1.5 * float(data["gp_radius"])
    targets = np.asarray(explore.get("targets", []), dtype=np.float64).reshape(-1, 3)
    contacts, misses = after["touch_points"], after["free_points"]
    fig, axes = plt.subplots(2, 2, figsize=(9, 8.5))
    planes = (((0, 1), "horizontal slice (z at the centre)"),
              ((0, 2), "vertical slice (y at the centre)"))  # fmt: skip
    for row, (cut, label) in enumerate(((before, "first look"),
                                        (after, f"after {n_touches} touches"))):  # fmt: skip
        post = episode_posterior(cut)
        for col, (ax_ids, title) in enumerate(planes):
            ax = axes[row, col]
            (a, b), mean, std = _slice(post, center, half, ax_ids, resolution)
            im = ax.pcolormesh(a, b, std, cmap="viridis", shading="auto")
            ax.contour(a, b, mean, levels=[0.0], colors="w", linewidths=1.5)
            if row == 0 and targets.size:
                ax.scatter(targets[:, ax_ids[0]], targets[:, ax_ids[1]], s=40,
                           facecolors="none", edgecolors="r", label="targets")  # fmt: skip
            if row == 1 and contacts.shape[0]:
                ax.scatter(contacts[:, ax_ids[0]], contacts[:, ax_ids[1]], s=14, c="r",
                           label="contacts")  # fmt: skip
            if row == 1 and misses.shape[0]:
                ax.scatter(misses[:, ax_ids[0]], misses[:, ax_ids[1]], s=40, c="orange",
                           marker="x", label="misses")  # fmt: skip
            ax.set_aspect("equal")
            ax.set_title(f"{label}: {title}", fontsize=9)
            ax.set_xlabel("xyz"[ax_ids[0]] + " (m)")
            ax.set_ylabel("xyz"[ax_ids[1]] + " (m)")
            fig.colorbar(im, ax=ax, label="posterior std of f")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, loc="upper right")
    title = caption(explore)
    if title is not None:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
