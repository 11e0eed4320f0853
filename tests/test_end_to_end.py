"""The end-to-end baseline's parts: the spatial softmax, the random-shift augmentation, and that
it learns from pixels what the frames alone tell."""


import numpy as np
import torch

from dmlram.models.end_to_end import EndToEndNet, SpatialSoftmax, random_shift, resize_frames

from conftest import train_briefly


def test_spatial_softmax_gives_the_peak_position():
    maps = torch.zeros(1, 2, 5, 7)
    maps[0, 0, 0, 6] = 50.0  # top right
    maps[0, 1, 4, 0] = 50.0  # bottom left
    x0, x1, y0, y1 = SpatialSoftmax((5, 7))(maps)[0].tolist()
    assert np.allclose([x0, y0, x1, y1], [1, -1, -1, 1], atol=1e-6)


def test_random_shift_crops_the_padded_image_at_a_random_offset():
    torch.manual_seed(0)
    x = torch.arange(2 * 3 * 6 * 6, dtype=torch.float32).reshape(2, 3, 6, 6)
    shifted = random_shift(x, 2)
    assert shifted.shape == x.shape
    padded = torch.nn.functional.pad(x, (2,) * 4, mode="replicate")
    for i in range(2):
        crops = [(dy, dx) for dy in range(5) for dx in range(5) if torch.equal(padded[i, :, dy:dy + 6, dx:dx + 6], shifted[i])]
        assert crops, i  # every image is one crop of its padded self, all channels alike
    assert not all(torch.equal(random_shift(x, 2), shifted) for _ in range(5))  # offsets vary


def test_the_network_learns_where_a_bright_square_is():
    """A target only the pixels carry (the square's column): the net's train loss falls well
    below the target's variance."""
    rng = np.random.default_rng(0)
    n, size = 256, 16
    cols = rng.integers(0, size - 4, n)
    frames = np.zeros((n, 9, size, size), np.uint8)
    for i, c in enumerate(cols):
        frames[i, :, 6:10, c:c + 4] = 255
    target = ((cols - cols.mean()) / cols.std()).astype(np.float32)[:, None]
    net = EndToEndNet(image_size=size, state_dim=2, action_dim=1, channels=[8, 8], hidden=16, dropout=0.0, shift=0)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    state = torch.zeros(n, 2)
    for _ in range(150):
        opt.zero_grad()
        loss = torch.nn.functional.mse_loss(net(torch.from_numpy(frames), state), torch.from_numpy(target))
        loss.backward()
        opt.step()
    assert loss.item() < 0.2


def test_resize_keeps_uint8_channels_first():
    rgb = np.full((32, 32, 3), 200, np.uint8)
    out = resize_frames([rgb, rgb], 16)
    assert out.shape == (2, 3, 16, 16) and out.dtype == np.uint8 and (out == 200).all()


def _two_blobs(n: int, size: int, rng):
    """Frames holding a red and a green square at random columns, an instruction naming one
    (one-hot: red, green), and the named square's column as the target."""
    frames = np.zeros((n, 9, size, size), np.uint8)
    cols = rng.integers(0, size - 4, (n, 2))
    named = rng.integers(0, 2, n)
    for i, (red, green) in enumerate(cols):
        frames[i, 0::3, 2:6, red:red + 4] = 255  # the red channel of each of the 3 frames
        frames[i, 1::3, 10:14, green:green + 4] = 255
    text = np.eye(2, dtype=np.float32)[named]
    target = cols[np.arange(n), named].astype(np.float32)
    return frames, text, ((target - target.mean()) / target.std())[:, None]


def _fit_blobs(text_dim: int) -> float:
    torch.manual_seed(0)
    frames, text, target = _two_blobs(512, 16, np.random.default_rng(0))
    net = EndToEndNet(image_size=16, state_dim=2, action_dim=1, channels=[8, 8], hidden=32, dropout=0.0, shift=0,
                      text_dim=text_dim)
    return train_briefly(net, frames, target, text if text_dim else None, steps=300, lr=3e-3)


def test_the_instruction_picks_which_of_two_blobs_the_net_points_at():
    """Two blobs, the instruction names one, the target is where the named one is: the net with
    FiLM on its maps learns it; the same net without the instruction cannot (it can only guess
    between the two, about half the target's variance left at best)."""
    with_language, without = _fit_blobs(2), _fit_blobs(0)
    assert with_language < 0.15 and without > 0.35, (with_language, without)


def test_the_film_shift_acts_on_the_keypoints():
    """FiLM's shift comes before the ReLU: with the scale at zero, two shifts move the keypoints
    (a shift after the nonlinearity adds a constant a spatial softmax ignores)."""
    torch.manual_seed(0)
    net = EndToEndNet(image_size=16, state_dim=2, action_dim=1, channels=[4, 4], hidden=8, dropout=0.0, shift=0,
                      text_dim=2).eval()
    with torch.no_grad():
        net.film.weight.zero_()
        net.film.bias.zero_()
        net.film.weight[4:, 0] = -3.0  # text (1, 0): every channel shifted down by 3; (0, 1): no shift
    frames = torch.from_numpy(_two_blobs(2, 16, np.random.default_rng(1))[0])
    a = net.keypoints_of(frames, torch.tensor([[1.0, 0.0]] * 2))
    b = net.keypoints_of(frames, torch.tensor([[0.0, 1.0]] * 2))
    assert not torch.allclose(a, b, atol=1e-4)
