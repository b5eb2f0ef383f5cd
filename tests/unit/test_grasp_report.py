"""``sugar-bc grasps``: libraries computed once per object, a resumable report, and the manifest that records it."""

import json

import pytest

from sugar_envs.scenes import grasp_report
from sugar_envs.scenes.catalogue import Catalogue, load_catalogue
from sugar_envs.scenes.grasp_report import GraspsConfig, manifest_with_report, read_report, report_path, run_grasps

KEYS = ("primitive/cube/red/small", "primitive/cylinder/blue/medium", "primitive/cone/red/small")


@pytest.fixture()
def small_catalogue(monkeypatch):
    full = load_catalogue("primitives")
    small = Catalogue("primitives", tuple(full.by_key()[k] for k in KEYS))
    monkeypatch.setattr(grasp_report, "load_catalogue", lambda name: small)
    return small


def test_report_is_resumable_and_feeds_the_manifest(small_catalogue, tmp_path, monkeypatch):
    config = GraspsConfig(catalogue="primitives", library_size=20, verify=0, grasp_cache=str(tmp_path))
    report = run_grasps(config, progress=False)
    assert sorted(report) == sorted(KEYS)
    assert report["primitive/cube/red/small"]["grasps"] == 20
    assert report["primitive/cone/red/small"]["grasps"] == 0  # its sides lean past the friction cone
    assert len(list(tmp_path.glob("*.npz"))) == 3
    path = report_path(str(tmp_path), "primitives", 20)
    with open(path, "a") as file:
        file.write('{"key": "half-writ')  # a kill in the middle of a line
    assert sorted(read_report(path)) == sorted(KEYS)

    def fail(job):
        raise AssertionError("a finished object was computed again")

    monkeypatch.setattr(grasp_report, "check_object", fail)
    assert run_grasps(config, progress=False).keys() == report.keys()
    manifest = manifest_with_report(small_catalogue.manifest(), str(tmp_path), "primitives", 20)
    assert [m["grasps"] for m in manifest] == [report[k]["grasps"] for k in KEYS]
    assert "primitive" in grasp_report.summary_by_source(report)
    json.dumps(manifest)


@pytest.mark.parametrize("bad", [dict(library_size=0), dict(verify=-1), dict(workers=0), dict(catalogue="x")])
def test_config_refuses_bad_values(bad):
    with pytest.raises(ValueError):
        GraspsConfig(**bad)
