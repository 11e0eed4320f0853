"""The spatial variant: the frozen backbones' mid-level maps, and the keypoint head that reads
them with the instruction on the maps (the stage on a tiny trained pipeline: tests/test_pipeline.py)."""

import numpy as np
import pytest
import torch

from dmlram.models.spatial import SpatialNet

from conftest import train_briefly


@pytest.mark.parametrize("backbone, stride", [("resnet", 8), ("vgg16", 8), ("efficientnet", 8), ("vit", 16)])
def test_each_backbone_gives_a_map_of_its_stated_stride(backbone, stride):
    from dmlram.features.maps import MapEmbedder

    m = MapEmbedder(backbone, "random", (32, 32), 0)
    maps = m.maps(np.zeros((3, 32, 32, 3), np.uint8))
    assert maps.shape == (3, *m.shape) and m.shape[1:] == (32 // stride, 32 // stride) and maps.dtype == np.float16
    assert m.describe()["layer"] and MapEmbedder.from_description(m.describe()).shape == m.shape
    with pytest.raises(ValueError, match=r"want \(N, 32, 32, 3\) uint8"):
        m.maps(np.zeros((1, 16, 16, 3), np.uint8))


def test_the_maps_of_a_pretrained_backbone_say_where_a_square_is():
    """A frozen ImageNet EfficientNet-Lite2's stride-8 map moves with the object: the map of a
    frame with a red square differs from the empty table's most near the square."""
    from dmlram.features.maps import MapEmbedder

    m = MapEmbedder("efficientnet_lite2", "imagenet", (128, 128), 0)
    frames = np.full((2, 128, 128, 3), 120, np.uint8)
    frames[1, 80:92, 24:36] = (220, 30, 20)
    maps = m.maps(frames).astype(np.float32)
    change = np.abs(maps[1] - maps[0]).sum(0)
    y, x = np.unravel_index(change.argmax(), change.shape)
    assert abs(y - 86 / 8) <= 1.5 and abs(x - 30 / 8) <= 1.5, (y, x)


def _two_blob_maps(n: int, rng):
    """Maps of 2 channels (a red and a green detector) holding one blob each at random cells, an
    instruction naming one (one-hot), and the named blob's column as the target."""
    maps = np.zeros((n, 3, 2, 8, 8), np.float16)
    cells = rng.integers(0, 8, (n, 2, 2))
    named = rng.integers(0, 2, n)
    for i in range(n):
        for c in range(2):
            maps[i, :, c, cells[i, c, 0], cells[i, c, 1]] = 4.0
    target = cells[np.arange(n), named, 1].astype(np.float32)
    return maps, np.eye(2, dtype=np.float32)[named], ((target - target.mean()) / target.std())[:, None]


def _fit(text_dim: int) -> float:
    torch.manual_seed(0)
    maps, text, target = _two_blob_maps(512, np.random.default_rng(0))
    net = SpatialNet(channels=2, map_hw=(8, 8), keypoints=4, state_dim=2, action_dim=1, hidden=32, dropout=0.0, text_dim=text_dim)
    return train_briefly(net, maps, target, text if text_dim else None, steps=250, lr=1e-2)


def test_the_instruction_on_the_maps_points_the_head_at_the_named_blob():
    """Two blobs, the instruction names one, the target is where the named one is: with FiLM on
    the keypoint maps the head learns it; without the instruction it can only guess between the
    two (about half the target's variance left at best)."""
    with_language, without = _fit(2), _fit(0)
    assert with_language < 0.15 and without > 0.35, (with_language, without)


@pytest.mark.parametrize("text_dim", [0, 3])
def test_training_on_a_batch_s_distinct_frames_computes_what_the_closed_loop_does(text_dim):
    """Training reads each distinct frame of a batch once (windows share frames) and the closed
    loop reads every window's frames: the same predictions, and the same keypoint layout as the
    spatial softmax of the end-to-end model (each keypoint's expected x, then y)."""
    from dmlram.models.end_to_end import SpatialSoftmax

    torch.manual_seed(0)
    net = SpatialNet(channels=5, map_hw=(4, 6), keypoints=3, state_dim=2, action_dim=2, hidden=8, dropout=0.0,
                     text_dim=text_dim).eval()
    net.map_mean.uniform_(-1, 1)
    net.map_std.uniform_(0.5, 2)
    frames = torch.randn(7, 5, 4, 6).half()
    # two episodes' windows: frames 0-2 and 3-6 (an episode's start repeats its first frame)
    inverse = torch.tensor([[0, 0, 1], [0, 1, 2], [4, 5, 6], [5, 6, 3]])
    episode_text = torch.randn(2, text_dim)
    text = episode_text[torch.tensor([0, 0, 1, 1])] if text_dim else None
    frame_text = episode_text[torch.tensor([0, 0, 0, 1, 1, 1, 1])] if text_dim else None
    state = torch.randn(4, 2)
    with torch.no_grad():
        closed_loop = net(frames[inverse], state, text)
        training = net.forward_unique(net.standardise(frames), inverse, state, text, frame_text)
        assert torch.allclose(training, closed_loop, atol=1e-6)
        if text_dim:
            return
        x = (frames.float() - net.map_mean[:, None, None]) / net.map_std[:, None, None]
        as_conv = SpatialSoftmax((4, 6))(torch.relu(net.points(x)))
        assert torch.allclose(net.cell_keypoints(net.standardise(frames)), as_conv, atol=1e-6)


def test_the_random_shift_moves_each_map_by_at_most_its_cells_and_only_in_training():
    torch.manual_seed(0)
    net = SpatialNet(channels=3, map_hw=(6, 7), keypoints=2, state_dim=2, action_dim=1, hidden=4, dropout=0.0, shift=1)
    x = torch.randn(16, 6 * 7, 3)
    grids, moved = x.view(16, 6, 7, 3), net.shifted(x).view(16, 6, 7, 3)
    offsets = set()
    for g, m in zip(grids, moved):
        # the cell (r, c) of the moved map is the original's (r + dy - 1, c + dx - 1): compare inside the edges
        found = [(dy, dx) for dy in range(3) for dx in range(3)
                 if torch.equal(m[1:-1, 1:-1], g[dy:dy + 4, dx:dx + 5])]
        assert found, "a map moved by more than one cell"
        offsets.add(found[0])
    assert len(offsets) > 3  # each map its own offset
    inverse, state = torch.tensor([[0, 1, 2], [3, 4, 5]]), torch.zeros(2, 2)
    net.train()  # no dropout here: only the shift can make two passes differ
    assert not torch.equal(net.forward_unique(x[:6], inverse, state), net.forward_unique(x[:6], inverse, state))
    net.eval()
    assert torch.equal(net.forward_unique(x[:6], inverse, state), net.forward_unique(x[:6], inverse, state))
