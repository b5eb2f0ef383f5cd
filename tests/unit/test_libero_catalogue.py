"""The LIBERO catalogue entries (optional extra): unique keys, files that exist, graspable sizes, centred geometry,
a held-out share, names in plain words and the same output every time. Skipped where no LIBERO asset package is
installed."""

import importlib.metadata
import importlib.util
import json
import re
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from sugar_envs.colors import COLOURS
from sugar_envs.scenes import libero
from sugar_envs.scenes.catalogue import CatalogueObject, is_heldout

if not libero.libero_asset_dirs():
    pytest.skip("no LIBERO asset package installed (the optional 'libero' extra)", allow_module_level=True)

LOW, HIGH = libero.EXTENT_RANGE


@pytest.fixture(scope="module")
def scan():
    return libero.scan_libero()


@pytest.fixture(scope="module")
def collision_meshes(scan):
    meshes = {}
    for obj in scan.objects:
        mesh = trimesh.load(libero.resolve(obj, "collision"), force="mesh", process=False)
        meshes[obj.key] = mesh.vertices * np.asarray(obj.shape["scale"]) + np.asarray(obj.shape["offset"])
    return meshes


def test_entries_are_unique_rigid_libero_objects(scan):
    keys = [o.key for o in scan.objects]
    assert len(keys) == len(set(keys)) and len(keys) >= 40
    assert keys == sorted(keys)
    for obj in scan.objects:
        assert obj.source == "libero" and obj.key.startswith("libero/") and obj.size == ""
        assert obj.licence == libero.LIBERO_LICENCE
        assert obj.shape["kind"] == "mesh" and len(obj.shape["scale"]) == 3 and len(obj.shape["offset"]) == 3
        assert not obj.shape["root"].startswith("/"), "the manifest must not depend on the machine"
    skipped = dict(scan.skipped)
    assert any(reason.startswith("articulated") for reason in skipped.values())
    left_out = {f"libero/{path.rsplit('/', 1)[-1]}" for path, reason in skipped.items()
                if not reason.startswith(("duplicate", "same name"))}
    assert not left_out & set(keys)


def test_files_exist_and_load(scan):
    for obj in scan.objects:
        for which in ("visual", "collision"):
            path = libero.resolve(obj, which)
            assert path.is_absolute() and path.is_file() and path.stat().st_size > 0, (obj.key, which)
        assert libero.resolve(obj, "visual").suffix == ".glb"
    with pytest.raises(ValueError):
        libero.resolve(CatalogueObject("primitive/cube/red/small", "primitive", "cube", "red", (1, 0, 0), "small",
                                       "train", "x"), "visual")


def test_collision_has_one_group_per_part(scan):
    for obj in scan.objects:
        text = libero.resolve(obj, "collision").read_text()
        entry = json.loads((libero.resolve(obj, "collision").parent / "entry.json").read_text())
        assert text.count("\no part_") == entry["collision_parts"] >= 1, obj.key


def test_extents_are_graspable_and_keep_plausible_mjcf_sizes(scan, collision_meshes):
    kept = 0
    for obj in scan.objects:
        vertices = collision_meshes[obj.key]
        longest = float(np.ptp(vertices, axis=0).max())
        assert LOW - 1e-4 <= longest <= HIGH + 1e-4, (obj.key, longest)
        scale = obj.shape["scale"]
        assert scale[0] == scale[1] == scale[2] > 0, obj.key
        if scale[0] == 1.0:
            kept += 1
        else:  # rescaled only when the MJCF's size is out of range, then to the nearest end of it
            assert min(abs(longest - LOW), abs(longest - HIGH)) < 1e-4, (obj.key, longest)
    assert kept >= len(scan.objects) // 2


def test_collision_bounding_boxes_are_centred(scan, collision_meshes):
    for obj in scan.objects:
        vertices = collision_meshes[obj.key]
        centre = (vertices.min(axis=0) + vertices.max(axis=0)) / 2
        assert np.abs(centre).max() < 1e-5, (obj.key, centre)


def test_splits_follow_is_heldout_and_both_are_drawn(scan):
    for obj in scan.objects:
        assert obj.split == ("heldout" if is_heldout(obj.category, obj.colour) else "train"), obj.key
    splits = [o.split for o in scan.objects]
    assert 0 < splits.count("heldout") < len(splits) / 2


def test_categories_and_colours_are_plain_names(scan):
    colour_names = {c.name for c in COLOURS}
    for obj in scan.objects:
        assert re.fullmatch(r"[a-z]+( [a-z]+)*", obj.category), obj.key
        assert obj.colour in colour_names, obj.key
        assert len(obj.rgb) == 3 and all(0.0 <= c <= 1.0 for c in obj.rgb), obj.key
    assert any(o.textured for o in scan.objects) and any(not o.textured for o in scan.objects)
    by_key = {o.key: o for o in scan.objects}
    if "libero/red_akita_black_bowl" in by_key:  # untextured: the MJCF's rgba is the render colour
        assert by_key["libero/red_akita_black_bowl"].rgb == (1.0, 0.0, 0.0)


@pytest.mark.parametrize(("name", "expected"), [
    ("red_akita_black_bowl", ("bowl", "red")),
    ("akita_black_bowl", ("bowl", "black")),
    ("white_bowl", ("bowl", "white")),
    ("ketchup", ("ketchup", None)),
    ("orange_juice", ("orange juice", None)),
    ("red_orange_juice", ("orange juice", "red")),
    ("white_yellow_mug", ("mug", "white")),
    ("bigger_alphabet_soup", ("alphabet soup", None)),
    ("chefmate_8_frypan", ("frying pan", None)),
    ("brown_rack", ("rack", None)),
    ("macaroni_and_cheese", ("macaroni and cheese", None)),
])
def test_name_words(name, expected):
    assert libero.name_words(name) == expected


def test_output_is_deterministic(scan, tmp_path, monkeypatch):
    again = libero.scan_libero()
    assert again == scan
    assert [o.manifest() for o in again.objects] == [o.manifest() for o in scan.objects]
    # a fresh build (empty cache) gives the same entry as the cached one
    obj = next((o for o in scan.objects if o.key == "libero/butter"), scan.objects[0])
    roots = libero.libero_asset_dirs()
    model, reason = libero.read_model(libero._find(roots, obj.shape["mjcf"]), roots)
    assert model is not None, reason
    monkeypatch.setenv("SUGAR_CACHE", str(tmp_path))
    fresh = libero.build_entry(model, roots)
    assert fresh["root"] == obj.shape["root"]
    assert (fresh["scale"], fresh["offset"], fresh["colour"], tuple(fresh["rgb"])) == (
        obj.shape["scale"], obj.shape["offset"], obj.colour, obj.rgb)
    assert (tmp_path / fresh["root"] / "collision.obj").read_bytes() == libero.resolve(obj, "collision").read_bytes()


def test_resolve_rebuilds_a_lost_cache(scan, tmp_path, monkeypatch):
    obj = min(scan.objects, key=lambda o: libero.resolve(o, "visual").stat().st_size)
    monkeypatch.setenv("SUGAR_CACHE", str(tmp_path))
    path = libero.resolve(obj, "collision")
    assert path.is_file() and str(path).startswith(str(tmp_path))


def test_no_packages_means_no_folders(monkeypatch):
    monkeypatch.setattr(importlib.util, "find_spec", lambda name: None)

    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(importlib.metadata, "distribution", missing)
    assert libero.libero_asset_dirs() == []


def test_import_needs_no_simulator():
    code = ("import sys, sugar_envs.scenes.libero as l; l.libero_asset_dirs(); "
            "print(sorted(m for m in ('sapien', 'mani_skill', 'torch') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
