"""Success rates with confidence intervals, tables and plots of an evaluation run."""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

from torch_gpis._optional import pyplot


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for z = 1.96); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def _rate(records: list[dict]) -> dict:
    n = len(records)
    k = sum(bool(r["success"]) for r in records)
    lo, hi = wilson_interval(k, n)
    return {
        "success_rate": k / n if n else float("nan"),
        "ci95": [lo, hi],
        "episodes": n,
        "successes": k,
    }


def summarize(records: list[dict]) -> dict:
    """``{"success_rate", "ci95", "episodes", "per_object", "per_shape_source", ...}``.

    ``per_object`` and ``per_shape_source`` map each value to its own rate and interval;
    ``per_object_and_source`` crosses them; ``failure_reasons`` counts the reasons given.
    """
    out = _rate(records)
    groups: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    reasons: dict[str, int] = defaultdict(int)
    for r in records:
        groups["per_object"][r["object"]].append(r)
        groups["per_shape_source"][r["shape_source"]].append(r)
        groups["per_object_and_source"][f"{r['object']}|{r['shape_source']}"].append(r)
        if not r["success"]:
            reasons[str(r.get("failure_reason") or "unknown")] += 1
    for key, g in groups.items():
        out[key] = {name: _rate(rs) for name, rs in sorted(g.items())}
    walls = [r["batch_wall_s"] / r["batch_size"] for r in records if "batch_wall_s" in r]
    out["seconds_per_episode"] = sum(walls) / len(walls) if walls else None
    out["failure_reasons"] = dict(sorted(reasons.items(), key=lambda kv: -kv[1]))
    return out


def format_table(summary: dict) -> str:
    """A plain-text table of the per-object and per-source rates."""

    def row(name: str, r: dict) -> str:
        lo, hi = r["ci95"]
        ci = f"[{lo:.2f}, {hi:.2f}]"
        return f"{name:32} {r['success_rate']:8.2f} {ci:>15} {r['episodes']:5d}"

    lines = [f"{'group':32} {'success':>8} {'95% CI':>15} {'n':>5}"]
    for key in ("per_object", "per_shape_source", "per_object_and_source"):
        lines += [row(name, r) for name, r in summary[key].items()]
    lines.append(row("all", summary))
    return "\n".join(lines)


def plot(records: list[dict], summary: dict, out: str | Path) -> list[Path]:
    """``success_by_object.png`` (bars with intervals) and ``success_by_placement.png``."""
    import numpy as np

    plt = pyplot()

    out = Path(out)
    paths = []
    objects = list(summary["per_object"])
    sources = list(summary["per_shape_source"])
    fig, ax = plt.subplots(figsize=(1.5 + 1.6 * len(objects), 3.5), constrained_layout=True)
    width = 0.8 / max(len(sources), 1)
    for j, src in enumerate(sources):
        rates, err = [], []
        for obj in objects:
            r = summary["per_object_and_source"].get(f"{obj}|{src}")
            p = r["success_rate"] if r else np.nan
            lo, hi = r["ci95"] if r else (np.nan, np.nan)
            rates.append(p)
            # a Wilson bound can round to just past the rate (e.g. all successes): clip at 0
            err.append([max(p - lo, 0.0), max(hi - p, 0.0)])
        x = np.arange(len(objects)) + (j - (len(sources) - 1) / 2) * width
        ax.bar(x, rates, width, yerr=np.array(err).T, capsize=3, label=src)
    ax.set_xticks(np.arange(len(objects)), [Path(o).stem for o in objects])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% CI)")
    ax.legend(fontsize=8)
    paths.append(out / "success_by_object.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(
        1, len(sources), figsize=(4 * len(sources), 3.6), squeeze=False, constrained_layout=True
    )
    for ax, src in zip(axes[0], sources, strict=True):
        rs = [r for r in records if r["shape_source"] == src]
        xy = np.array([r["position"] for r in rs]).reshape(-1, 2)
        ok = np.array([bool(r["success"]) for r in rs])
        ax.scatter(xy[ok, 0], xy[ok, 1], c="tab:green", marker="o", label="success")
        ax.scatter(xy[~ok, 0], xy[~ok, 1], c="tab:red", marker="x", label="failure")
        ax.set_title(src)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
    axes[0, 0].legend(fontsize=8)
    paths.append(out / "success_by_placement.png")
    fig.savefig(paths[-1], dpi=90)
    plt.close(fig)
    return paths
