"""scripts/success_by_size.py: settled sizes against the geometry placed, and the tables."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tests.helpers import load_script

pytest.importorskip("pybullet")


@pytest.fixture(scope="module")
def mod():
    return load_script("success_by_size")


def _record(obj, yaw=0.0, size=None, success=True, reasons=(None,), eid="e"):
    attempts = [{"attempt": k + 1, "reason": r} for k, r in enumerate(reasons)]
    return {"episode_id": eid, "object": obj, "position": [0.55, 0.0], "yaw": yaw,
            "extra": {} if size is None else {"size": list(size)}, "success": success,
            "failure_reason": reasons[-1], "grasp_attempts": attempts}  # fmt: skip


@pytest.mark.parametrize("yaw", [0.0, 0.4])
def test_an_upright_box_has_its_own_sizes_at_any_yaw(mod, yaw):
    s = mod.sizes(*mod.settled_vertices(_record("box", yaw, (0.06, 0.05, 0.10))))
    # it stands on its 6 x 5 cm face (PyBullet lets it sink by at most its contact margin)
    assert s["height"] == pytest.approx(0.10, abs=2e-3)
    # the caliper width is the shorter side whatever the yaw (the world box is not)
    assert s["width"] == pytest.approx(0.05, abs=1e-4)
    assert s["length"] == pytest.approx(math.hypot(0.06, 0.05), abs=1e-4)


def test_a_ball_is_as_wide_as_high(mod):
    s = mod.sizes(*mod.settled_vertices(_record("ball", size=(0.04,))))
    assert s["height"] == pytest.approx(0.08, abs=2e-3)
    # the equator's 32-gon: its narrowest width is 2 r cos(pi / 32)
    assert s["width"] == pytest.approx(0.08 * math.cos(math.pi / 32), abs=1e-4)
    assert s["length"] == pytest.approx(0.08, abs=1e-4)


def test_a_mesh_matches_its_convex_hulls_placed_by_the_similarity_script(mod):
    """The same settled hulls, placed by scripts/touch_similarity.py's own transform chain."""
    sim = load_script("touch_similarity")
    from torch_gpis.sim.batch import record_object

    rec = _record("random_urdfs/003/003.urdf", 0.7)
    s = mod.sizes(*mod.settled_vertices(rec))
    parts = sim.true_shape(record_object(rec))
    top = max(p.bounds[1][2] for p in parts)
    xy = np.vstack([p.vertices[:, :2] for p in parts])
    assert s["height"] == pytest.approx(top, abs=1e-6)  # the table top is at 0
    assert s["length"] == pytest.approx(
        np.linalg.norm(xy[:, None] - xy[None], axis=-1).max(), abs=1e-6)  # fmt: skip
    # the caliper width is at most the width across any direction, e.g. the world's axes
    for d in np.linspace(0, np.pi, 7):
        u = np.array([np.cos(d), np.sin(d)])
        assert s["width"] <= np.ptp(xy @ u) + 1e-9


def test_the_tables_count_bands_and_next_attempts_and_a_rerun_reads_them(mod, tmp_path,
                                                                          monkeypatch):  # fmt: skip
    lost, empty = "lost the object during the lift (x)", "no finger pressed"
    recs = [
        _record("box", 0.0, (0.06, 0.05, 0.10), True, (lost, None), eid="a"),
        _record("box", 0.0, (0.06, 0.05, 0.015), False, (empty, "object not lifted (0)"), eid="b"),
    ]
    path = tmp_path / "episodes.jsonl"
    path.write_text("".join(json.dumps(r) + "\n" for r in recs))
    out = tmp_path / "sizes.json"
    assert mod.main([str(path), "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    low = next(b for b in res["bands"]["height"] if b["from"] == 0.0)
    tall = next(b for b in res["bands"]["height"] if b["from"] == 0.08)
    assert (low["n"], low["success"], low["failures"]) == (1, 0, {"object not lifted": 1})
    assert (tall["n"], tall["success"]) == (1, 1)
    assert res["next_attempt"] == {
        "lost the object during the lift": {"followed": 1, "next_lifted": 1},
        "no finger pressed": {"followed": 1, "next_lifted": 0},
    }
    assert res["sizes"]["b"]["height"] == pytest.approx(0.015, abs=2e-3)

    def no_scene(record):
        raise AssertionError("the sizes were settled again")

    monkeypatch.setattr(mod, "settled_vertices", no_scene)
    assert mod.main([str(path), "--out", str(out)]) == 0
    assert json.loads(out.read_text())["sizes"] == res["sizes"]
