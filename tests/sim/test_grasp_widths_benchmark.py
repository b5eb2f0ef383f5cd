"""The grasp-width benchmark end to end on two primitive objects: every trial is a library grasp of its object
with the library's width, and the JSON's bins count the trials."""

import json

import numpy as np
import pytest

from benchmarks.grasp_widths import main
from sugar_envs.scenes.catalogue import load_catalogue
from sugar_envs.scenes.generate import library_seed, object_mesh
from sugar_envs.scenes.grasps import grasp_library

pytestmark = pytest.mark.sim


def test_the_benchmark_tries_library_grasps_and_bins_them(tmp_path, capsys):
    out = tmp_path / "widths.json"
    report = main(["--catalogue", "primitives", "--objects", "2", "--grasps-per-object", "3", "--library-size",
                   "40", "--out", str(out)])
    assert json.loads(out.read_text())["lift_rate"] == pytest.approx(report["lift_rate"])
    with_grasps = 2 - len(report["objects_without_grasps"])
    assert with_grasps >= 1 and len(report["trials"]) == 3 * with_grasps
    assert sum(row["trials"] for row in report["bins"]) == len(report["trials"])
    objects = load_catalogue("primitives").by_key()
    for trial in report["trials"]:
        obj = objects[trial["key"]]
        assert obj.split == "train"
        library = grasp_library(obj.key, object_mesh(obj), 40, library_seed(obj.key))
        assert trial["width"] == pytest.approx(float(library.widths[trial["grasp"]]))
    assert np.mean([t["lifted"] for t in report["trials"]]) == pytest.approx(report["lift_rate"])
    assert "| width (cm) |" in capsys.readouterr().out
