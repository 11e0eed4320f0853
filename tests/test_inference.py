"""Every inference optimisation keeps the plain fp32 eager model's numbers (dmlram.features.inference)."""

import functools
import threading

import numpy as np
import pytest
import torch
from torch import nn

from dmlram.core.params import ARCHITECTURES
from dmlram.features.backbones import build_embedder, resolve_weights
from dmlram.features.embedder import Embedder
from dmlram.features.inference import COMPILE_BREAK_EVEN_GFLOP, compile_available, fold_batchnorm, forward_gflop, should_compile

SIZE = 32
FP32_COSINE = 0.9999
BF16_COSINE = 0.99


@pytest.fixture(scope="module")
def frames():
    return torch.from_numpy(np.random.default_rng(0).integers(0, 255, (6, 3, 48, 48), dtype=np.uint8))


@functools.cache
def plain_model(name: str) -> nn.Module:
    """The reference: the backbone as built (fp32, eager, nothing folded)."""
    return build_embedder(name, resolve_weights(name, "random"), SIZE, seed=0)


@functools.cache
def embedder(name: str, precision: str) -> Embedder:
    return Embedder(name, "random", SIZE, precision, "cpu", seed=0)


def plain_fp32(name: str, frames: torch.Tensor) -> torch.Tensor:
    """The reference's embeddings: contiguous NCHW fp32, the same preprocessing."""
    with torch.inference_mode():
        return plain_model(name)(embedder(name, "fp32").preprocess(frames))


def min_cosine(a, b) -> float:
    return torch.nn.functional.cosine_similarity(torch.as_tensor(a).float(), torch.as_tensor(b).float()).min().item()


@pytest.mark.parametrize("name", ARCHITECTURES)
def test_fast_fp32_path_matches_the_plain_model(name, frames):
    e = embedder(name, "fp32")
    assert min_cosine(e.embed(frames), plain_fp32(name, frames)) >= FP32_COSINE


@pytest.mark.parametrize("name", ARCHITECTURES)
def test_bf16_path_matches_the_plain_fp32_model(name, frames):
    e = embedder(name, "bf16")
    assert e.describe()["precision"] == "bfloat16"
    assert min_cosine(e.embed(frames), plain_fp32(name, frames)) >= BF16_COSINE


@pytest.mark.parametrize("name,expected", [("resnet", 53), ("efficientnet", 49), ("vgg16", 0), ("vit", 0)])
def test_every_batchnorm_after_a_conv_is_folded(name, expected):
    folded, count = fold_batchnorm(plain_model(name))
    assert count == expected
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert any(isinstance(m, nn.BatchNorm2d) for m in plain_model(name).modules()) == (expected > 0)  # untouched
    assert embedder(name, "fp32").describe()["execution"]["batchnorm_folded"] == expected


def test_a_batchnorm_whose_conv_output_is_reused_is_left_alone():
    class Branch(nn.Module):
        def __init__(self):
            super().__init__()
            self.conv, self.bn = nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4)

        def forward(self, x):
            y = self.conv(x)
            return self.bn(y) + y  # folding would change the second use

    model = Branch().eval()
    model.bn.running_mean.uniform_()
    x = torch.randn(2, 3, 8, 8)
    folded, count = fold_batchnorm(model)
    assert count == 0
    torch.testing.assert_close(folded(x), model(x))


def test_flop_count_sees_vits_fused_attention():
    e = embedder("vit", "fp32")
    x = torch.zeros(1, 3, SIZE, SIZE)
    # at 32 px ViT-B/16 has 5 tokens: the 12 blocks' qkv, out and MLP matmuls alone are
    # 2 * 5 * 768 * (3*768 + 768 + 2*3072) FLOP each
    matmuls = 12 * 2 * 5 * 768 * (4 * 768 + 2 * 3072) / 1e9
    assert forward_gflop(e.model, x) >= matmuls


def test_compile_decision_follows_param_and_run_size():
    assert should_compile("resnet", "never", lambda: 1e9) == (False, "image.compile: never")
    if not compile_available()[0]:
        assert should_compile("resnet", "always", lambda: 0)[0] is False
        return
    assert should_compile("resnet", "always", lambda: 0)[0] is True
    assert should_compile("resnet", "auto", lambda: COMPILE_BREAK_EVEN_GFLOP / 10)[0] is False
    assert should_compile("resnet", "auto", lambda: COMPILE_BREAK_EVEN_GFLOP * 2)[0] is True
    assert should_compile("vit", "auto", lambda: COMPILE_BREAK_EVEN_GFLOP * 100)[0] is False


@pytest.mark.skipif(not compile_available()[0], reason="torch.compile needs a C++ compiler here")
def test_compiled_path_matches_the_plain_model_with_a_padded_last_batch(frames):
    # vgg16: the quickest of the backbones to compile; 6 frames in batches of 4 pad the last one
    e = Embedder("vgg16", "random", SIZE, "fp32", "cpu", seed=0)
    e.prepare(len(frames), batch_size=4, compile="always")
    assert e.compiled and e.describe()["execution"]["compiled"]
    out = np.concatenate([e.embed(frames[:4]), e.embed(frames[4:])])
    assert out.shape == (6, 4096)
    assert min_cosine(out, plain_fp32("vgg16", frames)) >= FP32_COSINE


def test_the_read_ahead_thread_stops_when_the_reader_stops_and_hands_over_errors(tiny_steps):
    from dmlram.data.contract import part_paths, read_meta
    from dmlram.features.featurize import decoded_parts, read_ahead

    meta = read_meta(tiny_steps[0])
    parts = [{"path": str(p), "first_row": e["first_row"]} for p, e in zip(part_paths(tiny_steps[0], meta), meta["parts"])]
    before = threading.active_count()
    batches = read_ahead(decoded_parts(parts, batch_size=4))
    first = next(batches)
    assert first["frames"].dtype == np.uint8 and first["frames"].shape[0] == 4
    assert first["episode"].tolist() == [0] * 4 and first["step"].tolist() == [0, 1, 2, 3]
    batches.close()  # the consumer gives up early: the producer must not stay blocked
    assert threading.active_count() == before

    def failing():
        yield 1
        raise ValueError("in the thread")

    with pytest.raises(ValueError, match="in the thread"):
        list(read_ahead(failing()))
    assert threading.active_count() == before
