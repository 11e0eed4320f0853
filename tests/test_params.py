import pytest

from dmlram.core.errors import ParamsError
from dmlram.core.params import validate_params

from conftest import tiny_params


def message(**overrides) -> str:
    with pytest.raises(ParamsError) as err:
        validate_params(tiny_params(**overrides))
    text = str(err.value)
    assert "\n" not in text
    return text


def test_the_project_params_are_valid():
    from dmlram.core.params import load_params

    from conftest import ROOT

    p = load_params(ROOT / "params.yaml")  # the file itself, not the tests' variant
    assert p.datasets == ["sim_kuka", "sim_bridge"] and p.seeds >= 3
    assert p.dataset("sim_kuka").scene == "kuka"


def test_negative_episodes_names_key_value_and_rule():
    assert message(**{"data.tiny.episodes": -3}).endswith("data.tiny.episodes: expected a positive integer, got -3")


def test_unknown_key_lists_allowed_keys():
    text = message(**{"window.state_histroy": 3})
    assert "window.state_histroy: unknown key" in text and "state_history" in text


def test_wrong_type():
    assert "image.batch_size" in message(**{"image.batch_size": "32"})


def test_unknown_backbone_lists_allowed():
    text = message(**{"image.compare": ["resnet", "alexnet"]})
    assert "image.compare.1" in text and "'vgg16', 'resnet', 'vit', 'efficientnet'" in text
    assert "'efficientnet_random'" in text and "alexnet" in text


def test_unknown_regressor():
    assert "state.compare.0" in message(**{"state.compare": ["xgb"], "state.regressor": "xgb"})


def test_headline_pair_must_be_compared():
    text = message(**{"image.backbone": "vit"})
    assert "image.backbone: 'vit' is not in image.compare ['resnet']" in text


def test_split_fractions_that_leave_no_training_episode_are_named_as_such():
    text = message(**{"window.val_fraction": 0.5, "window.test_fraction": 0.5})
    assert "window.val_fraction + window.test_fraction: 0.5 + 0.5 = 1 leaves no episode to train on" in text


def test_unknown_dataset():
    text = message(datasets=["tiny", "nope"])
    assert "datasets: 'nope' is not in the entries under data" in text


def test_unknown_source():
    text = message(**{"data.tiny.source": "hdf5"})
    assert "data.tiny.source" in text and "'sim', 'rlds'" in text


def test_a_camera_the_scene_lacks_is_refused_with_the_ones_it_has():
    text = message(**{"data.tiny.camera": "overhead"})
    assert "data.tiny.camera=overhead: the bridge scene has no such camera; it has moving, close, wrist" in text
    assert "it has fixed" in message(**{"data.tiny.scene": "kuka", "data.tiny.camera": "wrist"})


def test_a_perception_camera_the_scene_lacks_or_a_scene_that_is_not_is_refused():
    text = message(**{"perception.camera": {"bridge": "overhead"}})
    assert "perception.camera=overhead: the bridge scene has no such camera; it has moving, close, wrist" in text
    assert "perception.camera.mars: no such scene; the scenes are kuka, bridge" in message(**{"perception.camera": {"mars": "wrist"}})


def test_unknown_on_bad_episode():
    assert "data.on_bad_episode: expected one of 'drop' or 'fail', got 'skip'" in message(**{"data.on_bad_episode": "skip"})


def test_missing_weights_file():
    text = message(**{"image.weights": "/no/such/file.pth"})
    assert "image.weights" in text and "no such file" in text


def test_load_params_reports_missing_file(tmp_path):
    from dmlram.core.params import load_params

    with pytest.raises(ParamsError, match="not found"):
        load_params(tmp_path / "params.yaml")


def test_images_too_small_for_a_backbone_stop_at_validation():
    text = message(**{"data.tiny.image_size": 4})
    assert text.endswith("data.tiny.image_size: expected at least 32 px, got 4: smaller frames carry too little "
                         "for a pre-trained backbone to mean anything")
    assert "image.input_size: expected at least 32 px, got 16" in message(**{"image.input_size": 16})


def test_params_yaml_is_the_only_source_of_values():
    p = tiny_params()
    del p["fusion"]["patience"]
    with pytest.raises(ParamsError, match="fusion.patience: required key is missing"):
        validate_params(p)


def test_input_size_per_architecture_covers_the_ablation_variant():
    p = validate_params(tiny_params(**{"image.compare": ["resnet", "resnet_random"],
                                       "image.input_size": {"resnet": 48}}))
    assert p.image.input_size_for("resnet") == p.image.input_size_for("resnet_random") == 48
    text = message(**{"image.compare": ["resnet", "vit"], "image.input_size": {"resnet": 48}})
    assert "image.input_size: has no entry for vit" in text
