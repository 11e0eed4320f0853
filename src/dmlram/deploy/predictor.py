"""The exported headline model (`models/<D>/headline/`) one step of one episode at a time.

    from dmlram.deploy.predictor import HeadlinePredictor
    policy = HeadlinePredictor.load("models/sim_kuka/headline")
    policy.reset()
    action = policy.step(rgb_uint8_hxwx3, raw_state_vector)   # raw action units

A `dmlram.deploy.policy.HeadlinePolicy` of one episode: `step` embeds only the new frame, the two
earlier frames' embeddings and the recent states are kept, and the first observation of an
episode is repeated as history, as in training. For many episodes at once use
`HeadlinePolicy.select_action`.
"""

from __future__ import annotations

import numpy as np

from dmlram.core.errors import ContractError
from dmlram.deploy.policy import HeadlinePolicy


class HeadlinePredictor(HeadlinePolicy):
    @classmethod
    def load(cls, folder) -> HeadlinePredictor:
        return cls.from_pretrained(folder)

    def step(self, image: np.ndarray, state: np.ndarray) -> np.ndarray:
        """The raw action (float32) for one new observation of the current episode."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ContractError(f"image must be HxWx3 uint8, got shape {image.shape}")
        return self.select_action([image], [state])[0]
