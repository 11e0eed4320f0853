"""The exported headline model (`models/<D>/headline/`) one step of one episode at a time.

    from dmlram.deploy.predictor import HeadlinePredictor
    policy = HeadlinePredictor.load("models/sim_kuka/headline")
    policy.reset()
    action = policy.step({"image": rgb_uint8_hxwx3, "state": raw_state_vector})   # raw action units

A `dmlram.deploy.policy.HeadlinePolicy` of one episode: `step` embeds only the new frame, the two
earlier frames' embeddings and the recent states are kept, and the first observation of an
episode is repeated as history, as in training. For many episodes at once use
`HeadlinePolicy.select_action`.
"""

from __future__ import annotations

import numpy as np

from dmlram.deploy.policy import HeadlinePolicy, unpack_observation


class HeadlinePredictor(HeadlinePolicy):
    @classmethod
    def load(cls, folder) -> HeadlinePredictor:
        return cls.from_pretrained(folder)

    def step(self, image, state: np.ndarray | None = None) -> np.ndarray:
        """The raw action (float32) for one new observation of the current episode: a dict with
        one "image" (HxWx3 uint8) and one "state" (and optionally "instruction"), or the two."""
        if isinstance(image, dict):
            unpack_observation({k: [v] for k, v in image.items()})  # its keys, checked
            image, state = image["image"], image["state"]
        return self.select_action([image], [state])[0]
