"""scripts/pad_model_error.py on one episode: every GP contact beside its exact contact."""

from __future__ import annotations

import json
import math

import pytest

from tests.helpers import load_script

pytest.importorskip("pybullet")


def test_pad_contacts_are_within_the_sensor_geometry_of_the_exact_ones(tmp_path, capsys):
    mod = load_script("pad_model_error")
    out = tmp_path / "err.json"
    assert mod.main(["--objects", "random_urdfs:003-003", "--touches", "1", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    rows = res["contacts"]
    assert rows and {r["phase"] for r in rows} <= {"explore", "reach", "guard", "close"}
    for r in rows:
        err = math.dist(r["point"], r["exact_point"])
        # a pad's half-length (3 cm) bounds how far the cell centroid can be from the contact;
        # with the end cells it is within half a cell row plus half an end cell (about 1 cm)
        assert err < 0.012, r
        assert abs(math.hypot(*r["normal"]) - 1) < 1e-9
        assert abs(math.hypot(*r["exact_normal"]) - 1) < 1e-6
    first = res["summary"][0]
    assert first["phase"] == "all" and first["n"] == len(rows)
    assert 0 <= first["normal_rms_per_component"] < 1 and 0 <= first["past_pad_tip"] <= 1
    assert "stated noise" in capsys.readouterr().out
