"""Perceive, then act: where the named object and the place target are, from an episode's first
frame and its instruction, for the privileged control to act on (`PerceivedPolicy` in
dmlram.analysis.rollout.policies): frames in, actions out, no true pose read in the closed loop.

The frozen `spatial.backbone` maps of the frame (dmlram.features.maps), standardised per channel,
go through two 3x3 convolutions, the second FiLM-ed by the instruction's embedding (a scale and a
shift per channel before the ReLU, so that the instruction can select the object on the spatial
map, as CLIPort and RT-1 condition theirs), a 1x1 convolution to keypoints, a spatial softmax and
an MLP that regresses the task features (`dmlram.models.privileged.TASK_NAMES`, standardised).
Taught on rendered layouts (dmlram.sources.layouts) with the simulator's labels, as "learning by
cheating" teaches its student (sim only); early stopping on a tenth of the layouts (both namings
of a layout on one side), whose errors `fit_perception` reports: they chose the epoch, so they
are slightly optimistic; the closed loop judges on conditions no layout used."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dmlram.models.end_to_end import SpatialSoftmax
from dmlram.models.training import SavedModule, fit

VAL_SHARE = 0.1  # of the layouts: what early stopping watches
MLP_HIDDEN = 256


class PerceptionNet(SavedModule):
    def __init__(self, *, channels: int, map_hw: tuple[int, int], text_dim: int, out_dim: int, keypoints: int, width: int):
        super().__init__()
        self.config = {"channels": channels, "map_hw": [int(map_hw[0]), int(map_hw[1])], "text_dim": text_dim,
                       "out_dim": out_dim, "keypoints": keypoints, "width": width}
        # the train layouts' statistics: of the maps per channel, of the task features per column
        self.register_buffer("map_mean", torch.zeros(1, channels, 1, 1))
        self.register_buffer("map_std", torch.ones(1, channels, 1, 1))
        self.register_buffer("task_mean", torch.zeros(out_dim))
        self.register_buffer("task_std", torch.ones(out_dim))
        self.conv1 = nn.Conv2d(channels, width, 3, padding=1)
        self.conv2 = nn.Conv2d(width, width, 3, padding=1)
        self.film = nn.Linear(text_dim, 2 * width) if text_dim else None  # no instruction to read: none
        self.points = nn.Conv2d(width, keypoints, 1)
        self.keypoints = SpatialSoftmax(map_hw)
        self.mlp = nn.Sequential(nn.Linear(2 * keypoints + text_dim, MLP_HIDDEN), nn.ReLU(), nn.Linear(MLP_HIDDEN, out_dim))

    def forward(self, maps: torch.Tensor, text: torch.Tensor | None = None) -> torch.Tensor:
        """(N, C, H, W) maps as MapEmbedder gives them and (N, D) instruction embeddings -> (N,
        out_dim) standardised task features."""
        x = torch.relu(self.conv1((maps.float() - self.map_mean) / self.map_std))
        x = self.conv2(x)
        if self.film is not None:
            scale, shift = self.film(text).chunk(2, dim=1)
            x = x * (1 + scale[:, :, None, None]) + shift[:, :, None, None]
        points = self.keypoints(self.points(torch.relu(x)))
        return self.mlp(torch.cat([points, text], dim=1) if self.film is not None else points)

    @torch.inference_mode()
    def estimate(self, maps: np.ndarray, text: np.ndarray | None) -> np.ndarray:
        """(N, out_dim) task features in the scene's units."""
        t = torch.from_numpy(np.asarray(text, np.float32)) if self.film is not None else None
        return (self(torch.from_numpy(np.asarray(maps)), t) * self.task_std + self.task_mean).numpy()


def split_layouts(layout: np.ndarray, seed: int) -> np.ndarray:
    """A boolean val mask over rows: VAL_SHARE of the layouts, both namings of one on one side."""
    ids = np.unique(layout)
    val = np.random.default_rng(seed).choice(ids, max(1, round(len(ids) * VAL_SHARE)), replace=False)
    return np.isin(layout, val)


def fit_perception(maps: np.ndarray, task: np.ndarray, text: np.ndarray | None, layout: np.ndarray, hp, seed: int
                   ) -> tuple[PerceptionNet, dict]:
    """The perception head fitted on rendered layouts (maps (R, C, H, W), task (R, 7), text (R, D)
    or None where every layout has one instruction), early-stopped on VAL_SHARE of the layouts
    (`training.fit`): (the network, its report: the val layouts' errors against the train mean's)."""
    val = split_layouts(layout, seed)
    torch.manual_seed(seed)
    net = PerceptionNet(channels=maps.shape[1], map_hw=maps.shape[2:], text_dim=0 if text is None else text.shape[1],
                        out_dim=task.shape[1], keypoints=hp.keypoints, width=hp.width)
    train = maps[~val].astype(np.float32)
    net.map_mean.copy_(torch.from_numpy(train.mean(axis=(0, 2, 3))).view(1, -1, 1, 1))
    net.map_std.copy_(torch.from_numpy(np.maximum(train.std(axis=(0, 2, 3)), 1e-3)).view(1, -1, 1, 1))
    net.task_mean.copy_(torch.from_numpy(task[~val].mean(0)))
    net.task_std.copy_(torch.from_numpy(np.maximum(task[~val].std(0), 1e-6)))
    del train
    target = ((task - net.task_mean.numpy()) / net.task_std.numpy()).astype(np.float32)
    held = torch.from_numpy(maps)

    def take(rows: np.ndarray) -> dict:
        batch = {"maps": held[torch.from_numpy(rows)], "target": target[rows]}
        if text is not None:
            batch["text"] = torch.from_numpy(text[rows])
        return batch

    fitted = fit(net, lambda model, batch: model(batch["maps"], batch.get("text")), take, np.flatnonzero(~val),
                 np.flatnonzero(val), hp=hp, seed=seed)
    rows = np.flatnonzero(val)
    est = fitted.model.estimate(maps[rows], None if text is None else text[rows])
    return fitted.model, {"layouts": int(len(np.unique(layout))), "rows": len(layout), "val_layouts": int(len(np.unique(layout[rows]))),
                          **fitted.summary(), **errors_cm(est, task[rows], task[~val].mean(0))}


def errors_cm(estimate: np.ndarray, truth: np.ndarray, train_mean: np.ndarray) -> dict:
    """How far the estimated named object (xy) and place target are from the truth, in cm, beside
    the train mean's error (what a head that sees nothing gets)."""
    def cm(a, b) -> np.ndarray:
        return 100 * np.linalg.norm(a - b, axis=1)

    obj, target = cm(estimate[:, :2], truth[:, :2]), cm(estimate[:, 5:7], truth[:, 5:7])
    return {"named_object_xy_error_cm": {"median": round(float(np.median(obj)), 2), "mean": round(float(obj.mean()), 2),
                                         "within_2cm": round(float((obj < 2).mean()), 3)},
            "train_mean_object_xy_error_cm": round(float(cm(truth[:, :2], train_mean[None, :2]).mean()), 2),
            "target_xy_error_cm": {"median": round(float(np.median(target)), 2), "mean": round(float(target.mean()), 2)},
            "note": "on the val layouts, which chose the epoch: slightly optimistic"}


def perception_camera(cfg, hp) -> str:
    """The camera perception reads in sim dataset `cfg`'s scene: `perception.camera`'s for the
    scene, else the dataset's own. Its draws are the dataset camera's (dmlram.core.cameras), so
    the layouts and the closed loop's worlds are the same whichever camera perception reads."""
    return hp.camera.get(cfg.scene, cfg.camera)
