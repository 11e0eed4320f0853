"""The policies a rollout compares (the scripted one is the scene's own) and how the learned
ones are stepped together, one backbone call per control step."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dmlram.core import layout
from dmlram.core.errors import ContractError
from dmlram.data.contract import GRIPPER_THRESHOLD

POLICIES = ("scripted", "scripted_nearer", "corrective_expert", "privileged", "privileged_dagger", "headline", "image_only",
            "state_only", "mean_action",
            "spatial", "end_to_end", "headline_language", "headline_language_blind", "spatial_language",
            "spatial_language_blind", "end_to_end_language", "spatial_dagger", "spatial_language_dagger",
            "spatial_language_dagger_blind", "perceived", "perceived_blind")
LANGUAGE_POLICIES = ("headline_language", "spatial_language", "spatial_language_dagger")  # the ones with a blind control
BLIND_SUFFIX = "_blind"
SCRIPTED = {"scripted": "named", "scripted_nearer": "nearer"}  # the scene's own policies, and the object each takes
EXPERT = "corrective_expert"  # DAgger's labeller playing its own labels (ExpertPolicy)


def gripper_command(value: float) -> float:
    """The scene's gripper convention (1 open, 0 closed) from a continuous prediction."""
    return 1.0 if float(value) >= GRIPPER_THRESHOLD else 0.0


def to_command(raw: np.ndarray) -> np.ndarray:
    """A predicted raw action as played: continuous dimensions as predicted, gripper thresholded."""
    a = np.array(raw, dtype=np.float64).reshape(-1)
    a[6] = gripper_command(a[6])
    return a


class ExpertPolicy:
    """The corrective expert (`dmlram.sources.expert.CorrectiveExpert`) as a policy: rolled out
    with `run_lockstep(label=True, expert_share=1)`, every step plays its label and this policy's
    own action is never used. The reference for what DAgger's labels can teach."""

    needs_images = False
    embedder = None

    def reset(self, episodes: int | None = None) -> None:
        pass

    def __call__(self, which: list[int], rgbs, states) -> list[np.ndarray]:
        return [np.zeros(7) for _ in which]  # each replaced by the expert's label


class MeanActionPolicy:
    """The train-split mean action at every step."""

    needs_images = False
    embedder = None

    def __init__(self, norm: dict):
        self.action = to_command(np.asarray(norm["action_mean"]))

    def reset(self, episodes: int) -> None:
        pass

    def __call__(self, which: list[int], rgbs, states) -> list[np.ndarray]:
        return [self.action.copy() for _ in which]


class PrivilegedPolicy:
    """The privileged control (`dmlram.models.privileged`): its regressor on the state window (the
    histories of a state_only HeadlinePolicy over the same norm.json) and each episode's task
    features, which `brief` gives before the first step."""

    needs_images = False
    embedder = None

    def __init__(self, states, model):
        self.states, self.model = states, model
        self.task = None
        self.visited = None  # with `record`: each episode's input rows, step by step (DAgger's)

    def reset(self, episodes: int) -> None:
        self.states.reset(episodes)
        self.task = None
        if self.visited is not None:
            self.record(episodes)

    def record(self, episodes: int) -> None:
        """Keep the input rows of every step of `episodes` episodes from now on (`visited[i]`)."""
        self.visited = [[] for _ in range(episodes)]

    def brief(self, task: np.ndarray) -> None:
        self.task = np.asarray(task, np.float32)

    def __call__(self, which: list[int], rgbs, states) -> list[np.ndarray]:
        from dmlram.models.privileged import privileged_inputs
        from dmlram.models.state import predict_in_order

        if self.task is None:
            raise ValueError("the privileged control needs each episode's task features first (brief)")
        x = privileged_inputs(self.states.state_inputs(states, which), self.task[which])
        if self.visited is not None:
            for i, row in zip(which, x):
                self.visited[i].append(row)
        return [to_command(a) for a in self.states.to_raw(predict_in_order(self.model, x))]


class PerceivedPolicy:
    """Perceive, then act: the privileged control (`inner`, a PrivilegedPolicy) acting on task
    features estimated from each episode's first frame and instruction by the perception head
    (`dmlram.models.perception`), never on the true ones (`brief` is ignored). Frames in, actions
    out. `camera`: the one the head was taught on, the one its rollouts must render."""

    needs_images = True
    first_frame_only = True  # the closed loop renders no other frame of its worlds
    embedder = None  # nor computes their maps every step (Together)

    def __init__(self, inner, net, maps, text, camera: str):
        self.inner, self.net, self.maps, self.text, self.camera = inner, net, maps, text, camera
        self.known = self.instructions = None

    def reset(self, episodes: int) -> None:
        self.inner.reset(episodes)
        self.inner.brief(np.zeros((episodes, self.net.config["out_dim"]), np.float32))
        self.known, self.instructions = np.zeros(episodes, bool), None

    def instruct(self, instructions: list[str]) -> None:
        self.instructions = list(instructions)

    def brief(self, task: np.ndarray) -> None:
        pass  # the true task features: what this policy must not read

    def __call__(self, which: list[int], rgbs, states) -> list[np.ndarray]:
        new = [pos for pos, i in enumerate(which) if not self.known[i]]
        if new:  # an episode's first step: where its named object and target are, from its frame
            if self.net.film is not None and self.instructions is None:
                raise ValueError("perceived: the perception head reads each episode's instruction first (instruct)")
            text = self.text.embed([self.instructions[which[pos]] for pos in new]) if self.net.film is not None else None
            estimate = self.net.estimate(self.maps.maps(np.stack([rgbs[pos] for pos in new])), text)
            for pos, row in zip(new, estimate):
                self.inner.task[which[pos]], self.known[which[pos]] = row, True
        return self.inner(which, rgbs, states)


def perceived_policy(controller: PrivilegedPolicy, perception_path, language_dir=None) -> PerceivedPolicy:
    """The perception head saved at `perception_path` (perceive@D), with the map embedder, text
    encoder and camera its info names, in front of the privileged control `controller`."""
    from dmlram.features.maps import MapEmbedder
    from dmlram.models.end_to_end import text_embedder
    from dmlram.models.perception import PerceptionNet

    if perception_path is None or not Path(perception_path).is_file():
        raise ContractError(f"{perception_path}: not found; run `dvc repro` (perceive, with perception.layouts > 0, writes it)")
    net, info = PerceptionNet.load(perception_path)
    text = text_embedder(info["text_encoder"], language_dir) if net.film is not None else None
    return PerceivedPolicy(controller, net, MapEmbedder.from_description(info["maps"]), text, info["camera"])


class ModelPolicy:
    """The headline, or its image head or state regressor alone (a `dmlram.deploy.policy.HeadlinePolicy`
    of that kind), or the end-to-end baseline (`dmlram.models.end_to_end.EndToEndPolicy`: images,
    no embedder), as a rollout policy over several episodes stepped together
    (`dmlram.sources.lockstep.run_lockstep`): its raw actions played as the scene's commands. Each
    step embeds all episodes' new frames in one backbone call (on a CPU a batch of a few frames
    costs about what one does); the kinds share one loaded set of models."""

    def __init__(self, policy):
        self.policy = policy
        self.needs_images = policy.needs_images
        self.embedder = policy.embedder if self.needs_images else None
        self.takes_embeddings = self.embedder is not None

    def reset(self, episodes: int) -> None:
        self.policy.reset(episodes)

    def instruct(self, instructions: list[str]) -> None:
        if hasattr(self.policy, "instruct"):
            self.policy.instruct(instructions)

    def predict(self, which: list[int], rgbs, states, embedded=None) -> np.ndarray:
        """(len(which), A) raw actions (`HeadlinePolicy.select_action`). `embedded`: the frames'
        embeddings when the caller has computed them (`Together`)."""
        if not self.takes_embeddings:
            return self.policy.select_action(rgbs, states, episodes=which)
        return self.policy.select_action(rgbs, states, episodes=which, embedded=embedded)

    def __call__(self, which: list[int], rgbs, states, embedded=None) -> list[np.ndarray]:
        return [to_command(a) for a in self.predict(which, rgbs, states, embedded)]


def embed_with(embedder, rgbs):
    """One backbone call over frames: the pooled embeddings of a backbone embedder
    (`dmlram.deploy.policy.embed_frames`), or the maps of a `dmlram.features.maps.MapEmbedder`."""
    if hasattr(embedder, "maps"):
        return embedder.maps(rgbs)
    from dmlram.deploy.policy import embed_frames

    return embed_frames(embedder, rgbs)


class Together:
    """Several batched policies, `episodes` episodes each, as one policy over
    len(policies) * episodes worlds stepped together (world j: policy j // episodes, episode
    j % episodes), so that each backbone embeds the new frames of every policy that reads it in
    one call per step (the headline's pooled backbone, the spatial maps' trunk): on a small CPU
    the call's fixed cost dominates, and a batch of 14 frames can cost less than one of 7.
    (Batch composition can move bf16/fp32 rounding of an embedding; the run stays deterministic
    for a fixed set of policies and episodes.)"""

    def __init__(self, policies: list, episodes: int):
        self.policies, self.n = policies, episodes
        self.embedders = list({id(p.embedder): p.embedder for p in policies if p.embedder is not None}.values())
        self.needs_images = any(p.needs_images for p in policies)

    def reset(self, episodes: int | None = None) -> None:
        for policy in self.policies:
            policy.reset(self.n)

    def instruct(self, instructions: list[str]) -> None:
        """One instruction per world (policy k's episodes are worlds k*n .. k*n + n - 1)."""
        for k, policy in enumerate(self.policies):
            if hasattr(policy, "instruct"):
                policy.instruct(instructions[k * self.n:(k + 1) * self.n])

    def brief(self, task: np.ndarray) -> None:
        """One row of task features per world, to the policies that read them."""
        for k, policy in enumerate(self.policies):
            if hasattr(policy, "brief"):
                policy.brief(task[k * self.n:(k + 1) * self.n])

    def __call__(self, which: list[int], rgbs, states) -> list:
        embedded: dict = {}  # per embedder: (its frames' embeddings, the row of each position)
        for embedder in self.embedders:
            mine = [pos for pos, j in enumerate(which) if self.policies[j // self.n].embedder is embedder]
            if mine:
                embedded[id(embedder)] = (embed_with(embedder, [rgbs[pos] for pos in mine]),
                                          {pos: row for row, pos in enumerate(mine)})
        out: list = [None] * len(which)
        for k, policy in enumerate(self.policies):
            mine = [pos for pos, j in enumerate(which) if j // self.n == k]
            if not mine:
                continue
            episodes = [which[pos] % self.n for pos in mine]
            kwargs = {}
            if policy.embedder is not None:
                values, row_of = embedded[id(policy.embedder)]
                kwargs["embedded"] = values[[row_of[pos] for pos in mine]]
            actions = policy(episodes, [rgbs[pos] for pos in mine], [states[pos] for pos in mine], **kwargs)
            for pos, action in zip(mine, actions):
                out[pos] = action
        return out


class LanguageHeadlinePolicy:
    """The headline with language: the exported image and state models (a HeadlinePolicy's
    `input_predictions`) and the late fusion with the instruction as a third input
    (`dmlram.models.fusion.LateLanguageNet`), the instruction embedded by the frozen text encoder
    it was trained on (looked up in embed_language's table in the rollouts). `instruct` gives
    each episode's instruction before its first step."""

    def __init__(self, headline, net, encoder):
        self.headline, self.net, self.encoder = headline, net.eval(), encoder
        self.needs_images, self.embedder = True, headline.embedder
        self.text = None

    def reset(self, episodes: int = 1) -> None:
        self.headline.reset(episodes)
        self.text = None

    def instruct(self, instructions: list[str]) -> None:
        self.text = self.encoder.embed(instructions)

    def select_action(self, images, states, episodes: list[int] | None = None, embedded=None) -> np.ndarray:
        import torch

        from dmlram.models.fusion import stack_inputs

        if self.text is None:
            raise ValueError("a language policy needs each episode's instruction first (instruct)")
        which = list(range(len(states))) if episodes is None else list(episodes)
        image_pred, state_pred = self.headline.input_predictions(images, states, which, embedded)
        with torch.inference_mode():
            z = self.net(torch.from_numpy(stack_inputs(image_pred, state_pred)), torch.from_numpy(self.text[which])).numpy()
        return self.headline.to_raw(z)


def blind_instruction(text: str, vocabulary: list[str]) -> str:
    """The blind control's instruction for an episode: one of every instruction the scene can
    give, drawn by a generator seeded with the episode's own instruction (so the same whichever
    episodes are stepped beside it): the instructions shuffled across episodes."""
    import zlib

    return vocabulary[np.random.default_rng(zlib.crc32(text.encode())).integers(len(vocabulary))]


class Blind:
    """The blind control of a policy that reads the instruction: the same policy, given
    `blind_instruction` instead of its episode's own, so that the instruction no longer says
    which object of the episode's scene to take."""

    def __init__(self, inner, vocabulary: list[str]):
        self.inner, self.vocabulary = inner, list(vocabulary)
        self.needs_images, self.embedder = inner.needs_images, inner.embedder
        self.first_frame_only = getattr(inner, "first_frame_only", False)

    def reset(self, episodes: int) -> None:
        self.inner.reset(episodes)

    def instruct(self, instructions: list[str]) -> None:
        self.inner.instruct([blind_instruction(text, self.vocabulary) for text in instructions])

    def __call__(self, which: list[int], rgbs, states, **kwargs) -> list[np.ndarray]:
        return self.inner(which, rgbs, states, **kwargs)


def load_policies(headline_dir, names=POLICIES, end_to_end_models: dict | None = None, language_model=None,
                  language_dir=None, privileged_models: dict | None = None, scene: str | None = None,
                  spatial_models: dict | None = None, perception_path=None) -> dict:
    """{name: policy} for the learned and baseline policies among `names` (the scripted ones are
    None: the scene's own, `SCRIPTED`). A policy has `reset(episodes)`, `needs_images` and
    `(which, rgbs, states) -> [raw action]`, the batched form `run_lockstep` calls."""
    unknown = [n for n in names if n not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policies {unknown}; expected some of {POLICIES}")
    folder = Path(headline_dir)
    shared: dict = {}  # the models every policy reads once: the headline's set, the spatial map embedder

    def norm() -> dict:
        path = folder / layout.NORM_FILE
        if not path.is_file():
            raise ContractError(f"{path}: not found; run `dvc repro` (the export stage writes it)")
        return json.loads(path.read_text())

    def make(name: str):
        if name in SCRIPTED:
            return None
        if name == EXPERT:
            return ExpertPolicy()
        if name.endswith(BLIND_SUFFIX):
            from dmlram.sources.tasks import instruction_vocabulary

            return Blind(make(name[:-len(BLIND_SUFFIX)]), instruction_vocabulary(scene))
        if name in ("privileged", "privileged_dagger"):
            from dmlram.deploy.policy import HeadlinePolicy
            from dmlram.models.state import load_estimator

            path = (privileged_models or {}).get(name)
            if path is None or not Path(path).is_file():
                stage = "train_privileged" if name == "privileged" else "dagger, with dagger.rounds > 0,"
                raise ContractError(f"{path}: not found; run `dvc repro` ({stage} writes it)")
            return PrivilegedPolicy(HeadlinePolicy.from_pretrained(folder, "state_only"), load_estimator(Path(path)))
        if name == "perceived":  # the privileged control after its DAgger rounds where they ran
            models = privileged_models or {}
            ran = [n for n in ("privileged_dagger", "privileged") if n in models and Path(models[n]).is_file()]
            return perceived_policy(make(ran[0] if ran else "privileged"), perception_path, language_dir)
        if name.startswith("spatial"):  # the spatial variant, its language twin, either after the DAgger rounds
            from dmlram.models.spatial import SpatialPolicy

            path = (spatial_models or {}).get(name)
            if path is None or not Path(path).is_file():
                stage = "dagger_spatial, with dagger.rounds > 0," if name.endswith(layout.DAGGER_SUFFIX) else "train_spatial"
                raise ContractError(f"{path}: not found; run `dvc repro` ({stage} writes it)")
            policy = SpatialPolicy.from_files(path, norm(), language_dir, embedder=shared.get("maps"))
            shared["maps"] = policy.embedder  # Together embeds every spatial policy's frames in one call per step
            return ModelPolicy(policy)
        if name in ("end_to_end", "end_to_end_language"):
            from dmlram.models.end_to_end import EndToEndPolicy

            path = (end_to_end_models or {}).get(name)
            if path is None or not Path(path).is_file():
                raise ContractError(f"{path}: not found; run `dvc repro` with end_to_end.enabled: true")
            return ModelPolicy(EndToEndPolicy.from_files(path, norm(), language_dir))
        if name == "mean_action":
            return MeanActionPolicy(norm())
        from dmlram.deploy.policy import HeadlinePolicy

        if "headline" not in shared:
            # one set of models for every learned policy; the state model alone needs no backbone
            whole = any(n.startswith(("headline", "image_only")) for n in names)
            shared["headline"] = HeadlinePolicy.from_pretrained(folder, "headline" if whole else "state_only")
        if name == "headline_language":
            return ModelPolicy(language_policy(shared["headline"].view("headline"), language_model, language_dir))
        return ModelPolicy(shared["headline"].view(name))

    return {name: make(name) for name in names}


def language_policy(headline, model_path, language_dir=None) -> LanguageHeadlinePolicy:
    """The headline's models with the late-language fusion saved at `model_path` (fuse_strategies'
    replicate 0) and the embeddings of the text encoder its info names (`end_to_end.text_embedder`:
    embed_language's table in `language_dir`, or the encoder)."""
    from dmlram.models.end_to_end import text_embedder
    from dmlram.models.fusion import LateLanguageNet

    if model_path is None or not Path(model_path).is_file():
        raise ContractError(f"{model_path}: not found; run `dvc repro` (fuse_strategies writes it)")
    net, info = LateLanguageNet.load(model_path)
    return LanguageHeadlinePolicy(headline, net, text_embedder(info["text_encoder"], language_dir))
