"""``pretrain-eval``'s grasp test in the simulator: the shipped checkpoint's predicted grasps, the same refined on
the cloud, random library grasps, the library grasps nearest to the predicted ones, two top-down controls and the
predictions with their rotation or position swapped for the control's, each
tried in a close-and-lift on generated single objects, floating and on the table."""

import numpy as np
import pytest

from sugar_envs.scenes.corpus import generate_corpus
from sugar_envs.scenes.generate import SceneOptions
from sugar_policy.pretrain.data import CorpusArrays, GroupingSpec
from sugar_policy.pretrain.evaluate import PretrainEvalConfig, grasp_lift_rates, nearest_by_position
from sugar_policy.pretrain.run import load_pretrained_model

pytestmark = pytest.mark.sim


def test_nearest_library_grasp_by_position_matches_a_loop():
    rng = np.random.default_rng(0)
    library = np.tile(np.eye(4), (7, 1, 1))
    library[:, :3, 3] = rng.normal(size=(7, 3))
    pose = np.eye(4)
    pose[:3, 3] = rng.normal(size=3)
    index, distance = nearest_by_position(pose, library)
    loop = [float(np.sqrt(((library[j, :3, 3] - pose[:3, 3]) ** 2).sum())) for j in range(7)]
    assert index == int(np.argmin(loop)) and distance == pytest.approx(min(loop))
    assert nearest_by_position(library[3], library) == (3, 0.0)


def test_grasp_lift_rates_of_the_shipped_checkpoint(tmp_path):
    root = tmp_path / "heldout-single"
    generate_corpus(root, SceneOptions(kind="single", catalogue="primitives", grasp_library_size=40), seed=5,
                    count=2, shard_size=2, grasp_cache=tmp_path / "grasps", progress=False)
    model = load_pretrained_model("sugar-cpu")
    mc = model.config
    config = PretrainEvalConfig(checkpoint="sugar-cpu", data=str(tmp_path), out=str(tmp_path / "e.json"),
                                grasp_objects=2, grasps_per_object=3, device="cpu")
    single = CorpusArrays(root)
    rates, categories = grasp_lift_rates(model, single, GroupingSpec(mc.num_points, mc.num_groups, mc.group_size),
                                         config, "cpu")
    assert rates["objects"] == 2 and rates["predicted_trials"] == 6 and rates["random_trials"] == 6
    names = ("predicted", "refined", "random", "nearest_library", "topdown_centroid", "topdown_centroid_refined",
             "predicted_rotation_at_centroid", "topdown_at_predicted_position")
    for name in (f"{n}_lift_rate" for n in names):
        assert 0 <= rates[name] <= 1
    assert rates["random_lift_rate"] > 0  # most antipodal library grasps lift (0.82 on the default held-out split)
    assert 0 <= rates["nearest_library_distance_cm"] < 20
    assert rates["topdown_centroid_downward_share"] == 1.0  # straight down by construction
    assert 0 <= rates["predicted_downward_share"] <= 1 and 0 <= rates["random_downward_share"] <= 1
    # on the table: the objects with enough library grasps clear of it, each row with the same trials
    assert 1 <= rates["table_objects"] <= 2 and rates["table_trials"] == 3 * rates["table_objects"]
    for name in ("predicted", "refined", "random", "topdown_centroid", "topdown_centroid_refined"):
        assert 0 <= rates[f"table_{name}_lift_rate"] <= 1
    assert rates["table_random_lift_rate"] > 0 and 0 <= rates["table_predicted_clear_rate"] <= 1
    for prefix in ("", "table_"):  # the difference the grasp target reads, inside its interval
        difference = rates[f"{prefix}predicted_minus_random"]
        assert difference == pytest.approx(rates[f"{prefix}predicted_lift_rate"] - rates[f"{prefix}random_lift_rate"])
        low, high = rates[f"{prefix}predicted_minus_random_low"], rates[f"{prefix}predicted_minus_random_high"]
        assert low <= difference <= high
    # per category: the objects add up, and the trial-weighted rates give the overall ones back (3 trials each)
    assert set(categories) == {single.meta[i]["objects"][0]["category"] for i in range(2)}
    assert sum(row["objects"] for row in categories.values()) == 2
    assert sum(row.get("table_objects", 0) for row in categories.values()) == rates["table_objects"]
    for name in ("predicted", "random"):
        overall = sum(row[f"{name}_lift_rate"] * row["objects"] for row in categories.values()) / 2
        assert overall == pytest.approx(rates[f"{name}_lift_rate"])
