"""The bundled EfficientNet-Lite weights (Lite0: `efficientnet`, Lite2: `efficientnet_lite2`) are
ImageNet's, not merely loadable: real photos (scikit-image's chelsea, a cat; coffee, an espresso;
rocket) are classified as ImageNet says, at the native size and at the default input size, and
embed far apart; random weights do neither."""

import itertools
import sys

import numpy as np
import pytest
import torch
from torchvision import models

from dmlram.core.errors import WeightsError
from dmlram.features import backbones
from dmlram.features.backbones import build_classifier, build_embedder, checkpoint_path, preprocess_for, resolve_weights, spec
from dmlram.features.embedder import Embedder

skimage_data = pytest.importorskip("skimage.data")

PHOTOS = ("chelsea", "coffee", "rocket")
CATS = {281, 282, 285}  # tabby, tiger cat, Egyptian cat
ESPRESSO = 967
CATEGORIES = models.ResNet50_Weights.IMAGENET1K_V2.meta["categories"]  # ImageNet's class names, no download


def photos() -> list[torch.Tensor]:
    """uint8 CHW tensors of different sizes."""
    return [torch.from_numpy(getattr(skimage_data, n)()).permute(2, 0, 1).contiguous() for n in PHOTOS]


# architecture: (native size, the default image.input_size, tensors in its state dict)
BUNDLED = {"efficientnet": (224, 96, 296), "efficientnet_lite2": (260, 96, 386)}


def top5(arch: str, weights, size: int) -> list[list[int]]:
    model = build_classifier(arch, weights, size, seed=0)
    pre = preprocess_for(arch, size)
    with torch.inference_mode():
        logits = model(torch.cat([pre(p[None]) for p in photos()]))
    return logits.topk(5).indices.tolist()


def cosines(emb: np.ndarray) -> list[float]:
    e = emb / np.linalg.norm(emb, axis=1, keepdims=True)
    return [float(e[i] @ e[j]) for i, j in itertools.combinations(range(len(e)), 2)]


def embed(name: str, weights: str, size: int, precision: str = "fp32") -> np.ndarray:
    e = Embedder(name, weights, size, precision, "cpu", seed=0)
    return np.concatenate([e.embed(p[None]) for p in photos()])


@pytest.fixture(scope="module", params=sorted(BUNDLED))
def arch(request):
    return request.param


@pytest.fixture(scope="module")
def bundled(arch):
    return resolve_weights(arch, "imagenet")


def test_the_default_input_sizes_are_the_ones_checked_here():
    from conftest import base_params

    sizes = base_params()["image"]["input_size"]
    assert {a: sizes[a] for a in BUNDLED if a in sizes} == {a: default for a, (_, default, _) in BUNDLED.items() if a in sizes}


def test_class_names_are_imagenets():
    assert [CATEGORIES[i] for i in sorted(CATS)] == ["tabby", "tiger cat", "Egyptian cat"]
    assert CATEGORIES[ESPRESSO] == "espresso"


def test_bundled_file_resolves_without_network(arch, monkeypatch):
    def offline(*a, **k):
        raise OSError("offline")

    monkeypatch.setattr(torch.hub, "download_url_to_file", offline)
    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", offline)
    file = spec(arch).bundled.file
    w = resolve_weights(arch, "imagenet")
    assert w.used == "imagenet" and file in w.detail and "bundled" in w.detail
    assert checkpoint_path(arch).name == file


def test_checkpoint_maps_onto_timm_by_position(arch, bundled):
    raw = torch.load(checkpoint_path(arch), map_location="cpu", weights_only=True)
    assert len(raw) == len(bundled.state) == BUNDLED[arch][2] and next(iter(raw)) == "_conv_stem.weight"
    assert list(bundled.state) == [k for k, _ in backbones._timm_layout(arch)]
    assert all(torch.equal(a, b) for a, b in zip(raw.values(), bundled.state.values()))


@pytest.mark.parametrize("size", ["native", "default"])
def test_bundled_weights_know_imagenet_photos(arch, bundled, size):
    chelsea, coffee, _ = top5(arch, bundled, BUNDLED[arch][0 if size == "native" else 1])
    assert CATS & set(chelsea), [CATEGORIES[i] for i in chelsea]
    assert coffee[0] == ESPRESSO, [CATEGORIES[i] for i in coffee]


def test_random_weights_do_not(arch):
    chelsea, coffee, _ = top5(arch, resolve_weights(arch, "random"), BUNDLED[arch][0])
    assert not CATS & set(chelsea) and coffee[0] != ESPRESSO


@pytest.mark.parametrize("size", ["native", "default"])
def test_bundled_embeddings_of_different_photos_are_far_apart(arch, size):
    emb = embed(arch, "imagenet", BUNDLED[arch][0 if size == "native" else 1])
    assert emb.shape == (3, 1280) and np.isfinite(emb).all()
    assert max(cosines(emb)) < 0.5, cosines(emb)


def test_random_embeddings_are_not(arch):  # the contrast that makes the test above informative
    emb = embed(f"{arch}_random", "imagenet", 128)
    assert min(cosines(emb)) > 0.9, cosines(emb)


def test_embedding_is_the_classifiers_input(arch, bundled):
    pre = preprocess_for(arch, 128)
    x = torch.cat([pre(p[None]) for p in photos()])
    clf = build_classifier(arch, bundled, 128, seed=0)
    emb = build_embedder(arch, bundled, 128, seed=0)
    with torch.inference_mode():
        torch.testing.assert_close(clf.classifier(emb(x)), clf(x))


def test_bf16_embeddings_agree_with_fp32():
    fp32, bf16 = embed("efficientnet", "imagenet", 128), embed("efficientnet", "imagenet", 128, "bf16")
    cos = (fp32 * bf16).sum(1) / (np.linalg.norm(fp32, axis=1) * np.linalg.norm(bf16, axis=1))
    assert cos.min() >= 0.98, cos


def test_state_dict_files_in_either_naming(arch, bundled, tmp_path):
    ref = resolve_weights(arch, str(checkpoint_path(arch)))  # the reference naming
    timm_file = tmp_path / "timm.pth"
    torch.save(build_classifier(arch, bundled, 64, seed=0).state_dict(), timm_file)
    expected = bundled.state["conv_stem.weight"]
    for w in (ref, resolve_weights(arch, str(timm_file))):
        assert w.used == "file"
        assert torch.equal(build_embedder(arch, w, 64, seed=0).conv_stem.weight, expected)


def test_wrong_state_dict_does_not_fit(arch, tmp_path):
    raw = torch.load(checkpoint_path(arch), map_location="cpu", weights_only=True)
    raw["_conv_stem.weight"] = raw["_conv_stem.weight"][:16]
    other = "efficientnet" if arch != "efficientnet" else "efficientnet_lite2"  # the other Lite's file
    for i, state in enumerate([raw, {"conv1.weight": torch.zeros(64, 3, 7, 7)},
                               torch.load(checkpoint_path(other), map_location="cpu", weights_only=True)]):
        torch.save(state, tmp_path / f"{i}.pth")
        w = resolve_weights(arch, str(tmp_path / f"{i}.pth"))
        with pytest.raises(WeightsError, match=f"does not fit timm's {spec(arch).build.__name__}"):
            build_embedder(arch, w, 64, seed=0)


def test_without_the_package_imagenet_is_an_error_that_says_what_to_install(arch, monkeypatch):
    """A missing wheel for the headline is an error, never random weights."""
    bundled = spec(arch).bundled
    monkeypatch.setitem(sys.modules, bundled.module, None)  # import fails
    with pytest.raises(WeightsError, match=f"pip install {bundled.package}"):
        resolve_weights(arch, "imagenet")
