"""The policy refuses bad frames and observations with one line naming what came and what is
wanted, never casting: a float frame in [0, 1] cast to uint8 would be black."""

import numpy as np
import pytest

from dmlram.core.errors import ContractError
from dmlram.deploy.policy import check_frames, unpack_observation

GOOD = np.zeros((32, 32, 3), np.uint8)


def test_good_frames_pass_as_one_array():
    frames = check_frames([GOOD, GOOD + 1])
    assert frames.shape == (2, 32, 32, 3) and frames.dtype == np.uint8 and frames[1, 0, 0, 0] == 1


@pytest.mark.parametrize("frame, says", [
    (np.full((32, 32, 3), 0.5, np.float32), r"got float32 of shape \(32, 32, 3\); want uint8 0-255 \(values in \[0, 1\]"),
    (np.zeros((32, 32, 3), np.int64), r"got int64 .*want uint8 0-255"),
    (np.zeros((3, 32, 32), np.uint8), r"channels first; want HxWx3 uint8 RGB \(channels last"),
    (np.zeros((32, 32, 4), np.uint8), r"drop the alpha channel"),
    (np.zeros((32, 32), np.uint8), r"got uint8 of shape \(32, 32\); want HxWx3"),
])
def test_a_bad_frame_is_one_line_naming_what_came_and_what_is_wanted(frame, says):
    with pytest.raises(ContractError, match=says) as err:
        check_frames([GOOD, frame])
    assert "\n" not in str(err.value) and str(err.value).startswith("frame 1:")


def test_frames_of_two_sizes_are_refused():
    with pytest.raises(ContractError, match="want N frames of one size"):
        check_frames([GOOD, np.zeros((16, 16, 3), np.uint8)])


def test_an_observation_is_a_named_dict():
    images, states, text = unpack_observation({"image": [GOOD], "state": [np.zeros(3)], "instruction": ["lift it"]})
    assert len(images) == 1 and len(states) == 1 and text == ["lift it"]
    assert unpack_observation({"image": [GOOD], "state": [np.zeros(3)]})[2] is None
    with pytest.raises(ContractError, match=r"unknown key\(s\) \['rgb'\]; no \['image'\]"):
        unpack_observation({"rgb": [GOOD], "state": [np.zeros(3)]})
    with pytest.raises(ContractError, match="got a tuple; want a dict"):
        unpack_observation((GOOD, np.zeros(3)))
