"""A synthetic episode function with known outcomes, for testing and benchmarking the runner.

Each episode "succeeds" with a probability that falls off with its distance from the middle of
the table, decided by a hash of its parameters (so it is deterministic and independent of its
batch mates), after sleeping ``extra["seconds"]``. Options in ``extra`` make a batch misbehave
the way real workers do, to exercise the runner's recovery:

- ``"raise": True`` - the batch raises;
- ``"hang_marker": PATH`` - the first attempt writes its pid to PATH and sleeps ``extra["hang"]``
  seconds (long enough to be killed or time out); later attempts (PATH exists) run normally.

With ``record_data`` every episode also returns arrays (:func:`arrays`) under ``"_arrays"``, as
the grasp episodes do: variable-length sets and fixed fields, a function of the episode alone.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from pathlib import Path

import numpy as np


def outcome(episode: dict) -> bool:
    """Deterministic success of one synthetic episode."""
    x, y = episode["position"]
    p = math.exp(-((x - 0.55) ** 2 + y**2) / (2 * 0.15**2))
    key = json.dumps(
        {k: episode[k] for k in ("object", "position", "yaw", "shape_source", "seed")},
        sort_keys=True,
    )
    u = int(hashlib.sha256(key.encode()).hexdigest()[:8], 16) / 16**8
    return u < p


def arrays(episode: dict) -> dict[str, np.ndarray]:
    """Deterministic synthetic episode data (shapes as the grasp episodes record them)."""
    key = episode["episode_id"] if "episode_id" in episode else json.dumps(episode, sort_keys=True)
    rng = np.random.default_rng(int(hashlib.sha256(key.encode()).hexdigest()[:8], 16))
    n, k = int(rng.integers(5, 40)), int(rng.integers(0, 6))
    return {
        "cam_points": rng.normal(size=(n, 3)).astype(np.float32),
        "cam_normal_noise": rng.normal(size=(n, 3, 3)).astype(np.float32),
        "cam_normal_mask": rng.random(n) < 0.7,
        "touch_points": rng.normal(size=(k, 3)).astype(np.float32),
        "touch_pad": rng.integers(0, 6, size=k).astype(np.int32),
        "q_close": rng.normal(size=14).astype(np.float32),
        "lift_force": rng.random(6).astype(np.float32),
        "gp_radius": np.array(rng.random(), dtype=np.float32),
    }


def run_batch(episodes: list[dict], record_data: bool = False) -> list[dict]:
    """Synthetic batch function (see the module docs)."""
    extra = episodes[0].get("extra", {}) if episodes else {}
    if extra.get("raise"):
        raise RuntimeError("synthetic failure")
    marker = extra.get("hang_marker")
    if marker and not Path(marker).exists():
        Path(marker).write_text(str(os.getpid()))
        time.sleep(float(extra.get("hang", 60.0)))
    # TORCH_GPIS_SYNTHETIC_SECONDS slows episodes down from outside (tests that kill a run)
    seconds = float(os.environ.get("TORCH_GPIS_SYNTHETIC_SECONDS", extra.get("seconds", 0.0)))
    time.sleep(seconds * len(episodes))
    out = []
    for ep in episodes:
        ok = outcome(ep)
        out.append({"success": ok, "failure_reason": None if ok else "synthetic miss"})
        if record_data:
            out[-1]["_arrays"] = arrays(ep)
    return out


def run_queue(
    episodes: list[dict],
    record_data: bool = False,
    slots: int | None = None,
    on_result=None,
    device: str | None = None,
) -> list[dict]:
    """The same episodes as a queue (the runner's queue mode).

    Each result goes to ``on_result`` as its episode ends, after ``extra["seconds"]`` of its
    own; with ``hang_marker`` the first attempt hangs halfway through its queue. A ``device``
    given is echoed in every result.
    """
    extra = episodes[0].get("extra", {}) if episodes else {}
    if extra.get("raise"):
        raise RuntimeError("synthetic failure")
    seconds = float(os.environ.get("TORCH_GPIS_SYNTHETIC_SECONDS", extra.get("seconds", 0.0)))
    out = []
    for k, ep in enumerate(episodes):
        marker = ep.get("extra", {}).get("hang_marker")
        if marker and k == len(episodes) // 2 and not Path(marker).exists():
            Path(marker).write_text(str(os.getpid()))  # halfway through its first attempt
            time.sleep(float(ep["extra"].get("hang", 60.0)))
        time.sleep(seconds)
        ok = outcome(ep)
        res = {"success": ok, "failure_reason": None if ok else "synthetic miss"}
        if record_data:
            res["_arrays"] = arrays(ep)
        if device is not None:
            res["device"] = device
        if on_result is not None:
            on_result(k, res)
        out.append(res)
    return out
