"""The headline policy: the exported pair (an image head over a frozen backbone, a state
regressor and the late-fusion CNN) as one object that is saved, loaded, reset and asked for
actions, batched over episodes. Everything that runs the trained models outside training calls
it: `HeadlinePredictor.step` (one episode), the rollout stage (many episodes stepped together)
and the explain stage (its parts).

    policy = HeadlinePolicy.from_pretrained("models/sim_kuka/headline")
    policy.reset(episodes=4)
    actions = policy.select_action({"image": rgbs, "state": states})   # (4, A) raw action units, float32

An observation is a named dict, as LeRobot's policies take one: "image", N HxWx3 uint8 frames
(RGB, as the cameras recorded them); "state", N raw state vectors; "instruction", N texts
(optional: the headline reads no language, a language policy does). Frames of another dtype,
shape or channel order are refused with a line naming what came and what is wanted
(`check_frames`), never cast: a float frame in [0, 1] cast to uint8 is black.

`from_pretrained` / `save_pretrained` are the paired I/O of the folder (`models/<D>/headline/`):
the three fitted models (the networks in safetensors, the state model in skops: opening a folder
someone shared runs no code from it), the normalisation and a manifest with a format version
(a folder of an older format is refused with a line saying to re-export it). The export stage
writes the folder from the trained models' files (`dmlram.deploy.folder.export_files`, plain copies). `view("image_only")` or
`view("state_only")` is the same loaded models with one input model alone (the rollout's
ablations), with its own episode histories.

Per episode the policy keeps what a window holds: the embeddings of the last `frames` frames
and the last `state_history` standardised states, an episode's first observation repeated as
its history, as the window stage pads it. The models' forward passes are the ones training
calls (`ImageHead.forward`, `FusionCNN.forward`).
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import numpy as np

from dmlram.data.windows import push_history
from dmlram.deploy.folder import FILES, check_hashes, read_manifest, write_folder

KINDS = ("headline", "image_only", "state_only")
# what each kind runs (from_pretrained loads only that: the state model alone needs no backbone)
NEEDS = {"headline": ("embedder", "image_head", "state_model", "fusion"), "image_only": ("embedder", "image_head"),
         "state_only": ("state_model",)}


OBSERVATION_KEYS = ("image", "state", "instruction")


def check_frames(rgbs) -> np.ndarray:
    """N frames as one (N, H, W, 3) uint8 array, or a ContractError saying what came and what is wanted."""
    from dmlram.core.errors import ContractError

    frames = [np.asarray(r) for r in rgbs]
    if not frames:
        raise ContractError("image: no frame given; want N HxWx3 uint8 RGB frames")
    for i, f in enumerate(frames):
        got = f"frame {i}: got {f.dtype} of shape {tuple(f.shape)}"
        if f.ndim == 3 and f.shape[0] in (1, 3, 4) and f.shape[2] not in (3,):
            raise ContractError(f"{got}, channels first; want HxWx3 uint8 RGB (channels last: frame.transpose(1, 2, 0))")
        if f.ndim != 3 or f.shape[2] != 3:
            raise ContractError(f"{got}; want HxWx3 uint8 RGB" + (" (drop the alpha channel: frame[..., :3])"
                                                                  if f.ndim == 3 and f.shape[2] == 4 else ""))
        if f.dtype != np.uint8:
            hint = (" (values in [0, 1]: (frame * 255).round().astype(np.uint8))" if f.dtype.kind == "f" and f.size
                    and float(np.nanmax(f)) <= 1.0 else " (frame.astype(np.uint8) if its values are 0-255)")
            raise ContractError(f"{got}; want uint8 0-255{hint}")
        if f.shape != frames[0].shape:
            raise ContractError(f"{got}, frame 0 is {tuple(frames[0].shape)}; want N frames of one size")
    return np.stack(frames)


def embed_frames(embedder, rgbs):
    """(N, dim) torch embeddings of N HxWx3 uint8 frames (check_frames), in one backbone call."""
    import torch

    frames = torch.from_numpy(check_frames(rgbs)).permute(0, 3, 1, 2)
    return torch.from_numpy(embedder.embed(frames))


def unpack_observation(observation: dict) -> tuple[list, list, list | None]:
    """(images, states, instructions or None) of an observation dict (OBSERVATION_KEYS)."""
    from dmlram.core.errors import ContractError

    if not isinstance(observation, dict):
        raise ContractError(f"observation: got a {type(observation).__name__}; want a dict with keys "
                            f"{', '.join(OBSERVATION_KEYS)} (instruction optional)")
    unknown = sorted(set(observation) - set(OBSERVATION_KEYS))
    missing = [k for k in ("image", "state") if k not in observation]
    if unknown or missing:
        raise ContractError("observation: " + "; ".join(
            ([f"unknown key(s) {unknown}"] if unknown else []) + ([f"no {missing}"] if missing else []))
            + f"; want keys {', '.join(OBSERVATION_KEYS)} (instruction optional)")
    return list(observation["image"]), list(observation["state"]), observation.get("instruction")


class HeadlinePolicy:
    """The fused image + state models (`kind="headline"`), or one of its two input models alone."""

    def __init__(self, models: dict, kind: str = "headline"):
        if kind not in KINDS:
            raise ValueError(f"kind={kind!r}: expected one of {', '.join(KINDS)}")
        missing = [key for key in NEEDS[kind] if models.get(key) is None]
        if missing:
            raise ValueError(f"a {kind} policy needs {missing}, which were not loaded")
        self.models, self.kind = models, kind
        self.manifest, self.norm = models["manifest"], models["norm"]
        self.embedder, self.head = models.get("embedder"), models.get("image_head")
        self.state_model, self.fusion = models.get("state_model"), models.get("fusion")
        self.s_mean, self.s_std = np.asarray(self.norm["state_mean"]), np.asarray(self.norm["state_std"])
        self.needs_images = kind != "state_only"
        self.reset()

    @classmethod
    def from_pretrained(cls, folder, kind: str = "headline") -> HeadlinePolicy:
        """The policy in `folder`, loading only what `kind` runs (NEEDS)."""
        if kind not in KINDS:
            raise ValueError(f"kind={kind!r}: expected one of {', '.join(KINDS)}")
        folder = Path(folder)
        manifest = read_manifest(folder)
        needs = NEEDS[kind]
        check_hashes(folder, manifest, [k for k in ("image_head", "state_model", "fusion") if k in needs] + ["norm"])
        models = {"manifest": manifest, "norm": json.loads((folder / FILES["norm"]).read_text()), "infos": {}}
        if "state_model" in needs:
            from dmlram.models.state import load_estimator

            # predicted through models.state.predict_in_order: no worker threads, the same bits anywhere
            models["state_model"] = load_estimator(folder / FILES["state_model"])
        if "embedder" in needs:
            from dmlram.features.embedder import Embedder
            from dmlram.models.image import ImageHead

            features = manifest["features"]
            models["embedder"] = Embedder.from_description(features, device="cpu" if features["device"] == "cpu" else "auto")
            models["image_head"], models["infos"]["image_head"] = ImageHead.load(folder / FILES["image_head"])
        if "fusion" in needs:
            from dmlram.models.fusion import FusionCNN

            models["fusion"], models["infos"]["fusion"] = FusionCNN.load(folder / FILES["fusion"])
        return cls(models, kind)

    def save_pretrained(self, folder) -> dict:
        """Write these models as a policy folder that `from_pretrained` loads back to the same
        actions, bit for bit; returns the manifest."""
        from dmlram.models.state import save_estimator

        if self.kind != "headline":
            raise ValueError(f"save_pretrained: this policy holds its {self.kind} models only; save a headline policy")

        def write_model(key: str, path: Path) -> None:
            if key == "state_model":
                save_estimator(self.state_model, path)
            else:
                getattr(self, "head" if key == "image_head" else "fusion").save(path, self.models["infos"][key])

        manifest = {k: v for k, v in self.manifest.items() if k not in ("format_version", "files")}
        return write_folder(folder, write_model, self.norm, manifest)

    def view(self, kind: str) -> HeadlinePolicy:
        """The same loaded models as a policy of another kind, with histories of its own."""
        return type(self)(self.models, kind)

    def reset(self, episodes: int = 1) -> None:
        """Start `episodes` new episodes: every history is emptied."""
        self.embeddings = [deque(maxlen=self.manifest["frames"]) for _ in range(episodes)]
        self.states = [deque(maxlen=self.manifest["state_history"]) for _ in range(episodes)]

    def select_action(self, images, states=None, episodes: list[int] | None = None, embedded=None) -> np.ndarray:
        """(N, A) raw actions (float32) for the new observations of N episodes: an observation
        dict (`unpack_observation`), or `images` N HxWx3 uint8 frames (ignored by state_only) and
        `states` N raw state vectors; `episodes` which episode (0..reset's count - 1) each
        belongs to (default 0..N-1). `embedded`: the frames' (N, dim) embeddings when the caller
        has computed them (several policies sharing one backbone call)."""
        import torch

        from dmlram.models.fusion import stack_inputs

        if isinstance(images, dict):
            images, states, _ = unpack_observation(images)  # the headline reads no instruction

        image_pred, state_pred = self.input_predictions(images, states, episodes, embedded)
        if self.kind == "headline":
            with torch.inference_mode():
                z = self.fusion(torch.from_numpy(stack_inputs(image_pred, state_pred))).numpy()
        else:
            z = image_pred if self.kind == "image_only" else state_pred
        return self.to_raw(z)

    def input_predictions(self, images, states, episodes: list[int] | None = None, embedded=None):
        """(image model's, state model's) standardised predictions for the new observations (as
        `select_action` takes them; None for a model this kind does not run), the episodes'
        histories advanced: what the fusion reads (a language fusion too)."""
        import torch

        from dmlram.models.state import predict_in_order

        which = list(range(len(states))) if episodes is None else list(episodes)
        with torch.inference_mode():
            image_pred = state_pred = None
            if self.kind != "state_only":
                if embedded is None:
                    embedded = embed_frames(self.embedder, images)
                for row, i in enumerate(which):
                    push_history(self.embeddings[i], embedded[row])
                image_pred = self.head(torch.stack([torch.stack(list(self.embeddings[i])) for i in which])).numpy()
            if self.kind != "image_only":
                state_pred = predict_in_order(self.state_model, self.state_inputs(states, which))
        return image_pred, state_pred

    def state_inputs(self, states, which: list[int]) -> np.ndarray:
        """The state model's input rows for new raw states of episodes `which`, their histories
        advanced (`dmlram.data.windows.state_features` of the standardised window)."""
        from dmlram.data.windows import state_features

        self._check_states(states)
        for state, i in zip(states, which):
            push_history(self.states[i], (np.asarray(state, np.float64) - self.s_mean) / self.s_std)
        window = np.stack([np.concatenate(list(self.states[i])) for i in which]).astype(np.float32)
        return state_features(window, self.manifest["state_history"])

    def _check_states(self, states) -> None:
        from dmlram.core.errors import ContractError

        for i, state in enumerate(states):
            shape = np.shape(state)
            if shape != self.s_mean.shape:
                raise ContractError(f"state {i}: got shape {shape}; want ({len(self.s_mean)},), the raw state "
                                    f"vector of {', '.join(self.norm.get('state_names', [])[:3]) or 'the dataset'}, ...")

    def to_raw(self, standardised) -> np.ndarray:
        """Actions in raw units (float32) from the models' standardised scale."""
        from dmlram.data.windows import raw_actions

        return raw_actions(standardised, self.norm).astype(np.float32)
