import pytest

from conftest import tiny_params
from dmlram.errors import ParamsError
from dmlram.params import validate_params


def message(**overrides) -> str:
    with pytest.raises(ParamsError) as err:
        validate_params(tiny_params(**overrides))
    text = str(err.value)
    assert "\n" not in text
    return text


def test_the_project_params_are_valid():
    from conftest import base_params

    p = validate_params(base_params())
    assert p.datasets == ["sim_kuka", "sim_bridge"]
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
    assert "image.compare.1" in text and "'vgg16', 'resnet' or 'vit'" in text and "alexnet" in text


def test_unknown_regressor():
    assert "state.compare.0" in message(**{"state.compare": ["xgb"], "state.regressor": "xgb"})


def test_headline_pair_must_be_compared():
    text = message(**{"image.backbone": "vit"})
    assert "image.backbone: 'vit' is not in image.compare ['resnet']" in text


def test_unknown_dataset():
    text = message(datasets=["tiny", "nope"])
    assert "datasets: 'nope' is not in the entries under data" in text


def test_unknown_source():
    text = message(**{"data.tiny.source": "hdf5"})
    assert "data.tiny.source" in text and "'sim', 'rlds'" in text


def test_unknown_on_bad_episode():
    assert "data.on_bad_episode: expected one of 'drop' or 'fail', got 'skip'" in message(**{"data.on_bad_episode": "skip"})


def test_missing_weights_file():
    text = message(**{"image.weights": "/no/such/file.pth"})
    assert "image.weights" in text and "no such file" in text


def test_load_params_reports_missing_file(tmp_path):
    from dmlram.params import load_params

    with pytest.raises(ParamsError, match="not found"):
        load_params(tmp_path / "params.yaml")
