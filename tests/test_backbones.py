
import numpy as np
import pytest
import torch

from dmlram.core.errors import WeightsError
from dmlram.core.params import ARCHITECTURES, BACKBONES
from dmlram.data.features import read_features
from dmlram.features.backbones import SPECS, build_embedder, checkpoint_path, preprocess_for, resolve_weights, spec
from dmlram.features.embedder import Embedder
from dmlram.features.featurize import EmbedJob, featurize
from dmlram.features.inference import cpu_model, isa


@pytest.fixture
def torch_cache(tmp_path, monkeypatch):
    """An empty torch cache, and no network: downloads fail as they do offline."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path))
    torch.hub.set_dir(str(tmp_path / "hub"))

    def offline(*a, **k):
        raise OSError("offline")

    monkeypatch.setattr(type(SPECS["resnet"].weights), "get_state_dict", offline)
    yield tmp_path
    torch.hub.set_dir(str(tmp_path / "hub"))


def test_imagenet_offline_without_file_names_file_and_cache(torch_cache):
    with pytest.raises(WeightsError) as err:
        resolve_weights("resnet", "imagenet")
    path = checkpoint_path("resnet")
    assert path.name in str(err.value) and str(path.parent) in str(err.value)
    assert path.name == "resnet50-11ad3fa6.pth"


def test_state_dict_in_cache_is_really_loaded(torch_cache):
    torch.manual_seed(123)
    reference = SPECS["resnet"].build()
    path = checkpoint_path("resnet")
    path.parent.mkdir(parents=True)
    torch.save(reference.state_dict(), path)
    weights = resolve_weights("resnet", "imagenet")
    assert weights.used == "imagenet"
    model = build_embedder("resnet", weights, 32, seed=0)
    assert torch.equal(model.conv1.weight, reference.conv1.weight)
    # built on the meta device and the state assigned: no random init, no copy
    assert model.conv1.weight.data_ptr() == weights.state["conv1.weight"].data_ptr()
    assert not any(t.is_meta for t in [*model.parameters(), *model.buffers()])


def test_imagenet_without_its_file_is_an_error_that_says_how_to_get_it_and_downloads_nothing(torch_cache, monkeypatch):
    """No stage downloads: online or offline, the same params give the same outcome."""
    def download(*a, **k):
        raise AssertionError("a stage must not download weights")

    monkeypatch.setattr(torch.hub, "download_url_to_file", download)
    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", download)
    with pytest.raises(WeightsError, match=r"python -m dmlram.features.weights fetch vgg16") as err:
        resolve_weights("vgg16", "imagenet")
    assert "\n" not in str(err.value) and checkpoint_path("vgg16").name in str(err.value)


def test_auto_weights_are_refused_in_params_with_the_fix():
    from dmlram.core.params import validate_params

    from conftest import tiny_params

    with pytest.raises(Exception, match="`auto` is gone"):
        validate_params(tiny_params(**{"image.weights": "auto"}))
    with pytest.raises(Exception, match="has no entry for resnet"):
        validate_params(tiny_params(**{"image.weights": {"vit": "random"}}))
    ok = validate_params(tiny_params(**{"image.weights": {"resnet": "imagenet"}}))
    assert ok.image.weights_for("resnet") == "imagenet" and ok.image.weights_for("resnet_random") == "imagenet"


def test_the_weights_command_says_where_a_file_goes(torch_cache, capsys):
    from dmlram.features.weights import main

    assert main(["where", "vit", "efficientnet"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("vit: ") and out[0].endswith("(absent)") and str(torch_cache) in out[0]
    assert "efficientnet-lite0" in out[1] and out[1].endswith("(present)")


def test_wrong_architecture_file_is_rejected(tmp_path):
    path = tmp_path / "vit.pth"
    torch.save(SPECS["vit"].build().state_dict(), path)
    weights = resolve_weights("resnet", str(path))
    with pytest.raises(WeightsError, match="does not fit torchvision's resnet50"):
        build_embedder("resnet", weights, 32, seed=0)
    (tmp_path / "junk.pth").write_bytes(b"junk")
    with pytest.raises(WeightsError, match="cannot be read as a torch state dict"):
        resolve_weights("resnet", str(tmp_path / "junk.pth"))


def test_random_weights_are_seeded():
    w = resolve_weights("resnet", "random")
    a, b, c = (build_embedder("resnet", w, 32, seed=s).conv1.weight for s in (0, 0, 1))
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("name", ["resnet", "vit", "efficientnet", "efficientnet_random"])
def test_embedding_dims(name):
    e = Embedder(name, "random", 32, "fp32", "cpu", seed=0)
    out = e.embed(torch.randint(0, 255, (2, 3, 40, 40), dtype=torch.uint8))
    assert out.shape == (2, spec(name).dim) and np.isfinite(out).all()


def test_bf16_agrees_with_fp32():
    images = torch.randint(0, 255, (4, 3, 48, 48), dtype=torch.uint8)
    fp32 = Embedder("resnet", "random", 32, "fp32", "cpu", seed=0).embed(images)
    bf16 = Embedder("resnet", "random", 32, "bf16", "cpu", seed=0).embed(images)
    cos = (fp32 * bf16).sum(1) / (np.linalg.norm(fp32, axis=1) * np.linalg.norm(bf16, axis=1))
    assert cos.min() >= 0.99, cos


def test_each_frame_embedded_once(tiny_steps, tmp_path, monkeypatch):
    path, meta = tiny_steps
    seen = []
    original = Embedder.embed
    monkeypatch.setattr(Embedder, "embed", lambda self, batch: seen.append(len(batch)) or original(self, batch))
    info = featurize(path, tmp_path / "f", EmbedJob("resnet", "random", 32, "fp32", "cpu", 0, batch_size=7), engine="local")
    emb, back, keys = read_features(tmp_path / "f")
    assert sum(seen) == meta["steps"] == len(emb) == info["frames"]
    assert keys[:, 1].tolist() == [s for e in meta["episode_info"] for s in range(e["steps"])]
    assert back["weights_used"] == "random" and back["precision"] == "float32" and back["input_size"] == 32
    # what ran is recorded: a tiny run stays eager, resnet's BatchNorms are folded, the CPU is named
    assert back["execution"]["compiled"] is False and "below" in back["execution"]["compile_reason"]
    assert back["execution"]["batchnorm_folded"] == 53 and back["execution"]["channels_last"] is True
    assert back["hardware"].startswith(cpu_model()) and back["hardware"].endswith(f"({isa()})")


def test_every_backbone_name_has_a_spec_and_preprocessing():
    for name in BACKBONES:
        arch = name.removesuffix("_random")
        assert spec(name) is SPECS[arch]
        assert preprocess_for(name, 64) == preprocess_for(arch, 64)
    with pytest.raises(WeightsError, match="unknown"):
        spec("alexnet")


@pytest.mark.parametrize("arch", ["vgg16", "resnet", "vit"])
def test_torchvision_preprocessing_is_the_weights_enums(arch):
    t = SPECS[arch].weights.transforms()
    p = preprocess_for(arch, None)
    assert (p.resize, p.crop, p.mean, p.std) == (t.resize_size[0], t.crop_size[0], tuple(t.mean), tuple(t.std))
    assert p.interpolation == t.interpolation.value == "bilinear"


def test_efficientnet_preprocessing_is_timms():
    assert preprocess_for("efficientnet", None) == preprocess_for("efficientnet", 224)
    p = preprocess_for("efficientnet", 224)
    assert (p.resize, p.crop, p.mean, p.std, p.interpolation) == (256, 224, (0.5,) * 3, (0.5,) * 3, "bicubic")
    assert preprocess_for("efficientnet", 96).resize == 110  # crop / 0.875, rounded up
    out = p(torch.randint(0, 255, (2, 3, 300, 260), dtype=torch.uint8))
    assert out.shape == (2, 3, 224, 224) and out.min() >= -1 and out.max() <= 1


@pytest.mark.parametrize("arch", ARCHITECTURES)
def test_random_variant_reads_no_file_whatever_is_requested(arch, tmp_path, monkeypatch):
    def no_load(*a, **k):
        raise AssertionError("a _random backbone must not read weights")

    monkeypatch.setattr(torch, "load", no_load)
    for requested in ("imagenet", "random", str(tmp_path / "missing.pth")):
        w = resolve_weights(arch + "_random", requested)
        assert (w.requested, w.used, w.state) == (requested, "random", None)
        assert "pretraining ablation" in w.detail


def test_random_variant_is_the_architecture_with_seeded_weights():
    a = build_embedder("efficientnet_random", resolve_weights("efficientnet_random", "imagenet"), 32, seed=3)
    b = build_embedder("efficientnet", resolve_weights("efficientnet", "random"), 32, seed=3)
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)
