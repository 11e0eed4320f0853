"""The one place that knows what params.yaml may contain.

Every stage calls `load_params()` first; a wrong key, type or value stops it with one line that
names the key, the value and what is allowed, before any expensive work.
The models here hold the rules, not values: every key is required, so params.yaml is the one
place where defaults live.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from dmlram.core.cameras import CAMERAS, camera_of
from dmlram.core.errors import ParamsError

# Backbone architectures (dmlram.features.backbones documents each). `<arch>_random` is the pretraining
# ablation: the same architecture with seeded random weights, whatever image.weights says.
ARCHITECTURES = ("vgg16", "resnet", "vit", "efficientnet", "efficientnet_lite2")
RANDOM_SUFFIX = "_random"
BACKBONES = ARCHITECTURES + tuple(a + RANDOM_SUFFIX for a in ARCHITECTURES)
REGRESSORS = ("rf", "sgd")
Backbone = Literal[BACKBONES]
Architecture = Literal[ARCHITECTURES]
Regressor = Literal[REGRESSORS]


def backbone_architecture(name: str) -> tuple[str, bool]:
    """(architecture, forced random weights) of a backbone name, e.g. 'resnet_random' -> ('resnet', True)."""
    if name.endswith(RANDOM_SUFFIX):
        return name[: -len(RANDOM_SUFFIX)], True
    return name, False
# Replicate r of every trained model (`seeds`) has the base seed seed + r * REPLICATE_SEED_STRIDE;
# its folds use base + 1 + k, so the stride keeps every (replicate, fold) seed distinct for any
# realistic number of folds. A random twin's replicate r also draws its weights with it.
REPLICATE_SEED_STRIDE = 1000


def replicate_seed(seed: int, replicate: int) -> int:
    return seed + replicate * REPLICATE_SEED_STRIDE


WEIGHT_KEYWORDS = ("imagenet", "random")  # or a state-dict file; never guessed from what a machine has
PosInt = Annotated[int, Field(gt=0)]
# Below this a frame carries too little for a pre-trained backbone to mean anything.
MIN_IMAGE_PX = 32
ImagePx = Annotated[int, Field(ge=MIN_IMAGE_PX)]
Fraction = Annotated[float, Field(gt=0, lt=1)]
DATASET_NAME = re.compile(r"^[A-Za-z0-9_]+$")


def _unique(key: str, values: list) -> None:
    dup = sorted({v for v in values if values.count(v) > 1})
    if dup:
        raise ValueError(f"{key}: each entry may appear once, {dup} repeats")


def _member(key: str, value, allowed, where: str) -> None:
    if value not in allowed:
        listed = ",".join([*allowed, value])
        example = f" (e.g. `dvc exp run -S '{where}=[{listed}]' -S {key}={value}`)" if where.endswith(".compare") else ""
        raise ValueError(f"{key}: {value!r} is not in {where} {list(allowed)}: add it there{example} or pick one of those")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class SimData(_Strict):
    """A PyBullet scene (see dmlram.sources.scene)."""

    source: Literal["sim"]
    scene: Literal["kuka", "bridge"]
    episodes: PosInt
    max_steps: PosInt
    image_size: ImagePx
    action_noise: Annotated[float, Field(ge=0)]
    seed: int
    camera: str  # one of the scene's (dmlram.core.cameras; DataParams checks it)


class RldsData(_Strict):
    """An RLDS dataset read with TFDS (see dmlram.sources.rlds)."""

    source: Literal["rlds"]
    path: str
    layout: Literal["auto", "bridge_dataset", "oxe_bridge", "oxe_kuka"]
    splits: Annotated[list[str], Field(min_length=1)]
    max_episodes: PosInt
    camera: Optional[str]
    image_size: Optional[ImagePx]
    resize: Literal["pad", "crop"]


DatasetConfig = Annotated[Union[SimData, RldsData], Field(discriminator="source")]


class DataParams(BaseModel):
    # every key but on_bad_episode is a dataset entry, validated as DatasetConfig
    model_config = ConfigDict(extra="allow", strict=True, frozen=True)
    __pydantic_extra__: dict[str, DatasetConfig] = Field(init=False)
    on_bad_episode: Literal["drop", "fail"]

    @property
    def entries(self) -> dict[str, Any]:
        return dict(self.__pydantic_extra__ or {})

    @model_validator(mode="after")
    def _check(self):
        for name, cfg in self.entries.items():
            if isinstance(cfg, SimData):
                try:
                    camera_of(cfg.scene, cfg.camera)
                except ValueError as exc:
                    raise ValueError(f"data.{name}.{exc}") from None
        return self


class WindowParams(_Strict):
    state_history: PosInt
    val_fraction: Fraction
    test_fraction: Fraction
    folds: Annotated[int, Field(ge=2)]

    @model_validator(mode="after")
    def _check(self):
        total = self.val_fraction + self.test_fraction
        if total >= 1:
            raise ValueError(f"window.val_fraction + window.test_fraction: {self.val_fraction} + {self.test_fraction} = "
                             f"{total:g} leaves no episode to train on; make their sum below 1 (e.g. 0.15 and 0.34)")
        return self


class TrainingParams(_Strict):
    """What every network trained with dmlram.models.training.fit reads: AdamW, mini-batches,
    early stopping on the val episodes, and its dropout."""

    dropout: Annotated[float, Field(ge=0, lt=1)]
    lr: Annotated[float, Field(gt=0)]
    weight_decay: Annotated[float, Field(ge=0)]
    epochs: PosInt
    patience: PosInt
    batch_size: PosInt


class HeadParams(TrainingParams):
    hidden: PosInt


class ImageParams(_Strict):
    compare: Annotated[list[Backbone], Field(min_length=1)]
    backbone: Backbone
    # one for every backbone, or per architecture (a `<arch>_random` ablation is random whatever it says)
    weights: Union[str, dict[Architecture, str]]
    precision: Literal["auto", "fp32", "bf16"]
    device: Literal["auto", "cpu", "cuda"]
    compile: Literal["auto", "always", "never"]  # torch.compile (dmlram.features.inference.should_compile)
    feature_dtype: Literal["float32", "float16"]  # how features are stored (float16 halves disk and memory)
    buffer_parts: PosInt  # feature parts a model trained on features reads at a time (its shuffle buffer)
    # one size for every backbone, or per architecture (a `<arch>_random` ablation uses its arch's)
    input_size: Union[Optional[ImagePx], dict[Architecture, Optional[ImagePx]]]
    batch_size: PosInt
    head: HeadParams

    def input_size_for(self, backbone: str) -> int | None:
        """The crop size backbone B is fed (None: its weights' native size)."""
        if not isinstance(self.input_size, dict):
            return self.input_size
        return self.input_size[backbone_architecture(backbone)[0]]

    def weights_for(self, backbone: str) -> str:
        """The weights backbone B is stated to use: imagenet, random or a state-dict path."""
        if not isinstance(self.weights, dict):
            return self.weights
        return self.weights[backbone_architecture(backbone)[0]]

    @model_validator(mode="after")
    def _check(self):
        _unique("image.compare", self.compare)
        if isinstance(self.input_size, dict):
            for b in self.compare:
                if backbone_architecture(b)[0] not in self.input_size:
                    arch = backbone_architecture(b)[0]
                    raise ValueError(f"image.input_size: has no entry for {arch} (used by image.compare's {b}); "
                                     f"add `{arch}: <pixels>` or give one size for all")
        _member("image.backbone", self.backbone, self.compare, "image.compare")
        stated = self.weights if isinstance(self.weights, dict) else {"(every backbone)": self.weights}
        for b in self.compare:
            arch = backbone_architecture(b)[0]
            if isinstance(self.weights, dict) and arch not in self.weights:
                raise ValueError(f"image.weights: has no entry for {arch} (used by image.compare's {b}); "
                                 f"add `{arch}: imagenet` or `{arch}: random`")
        for arch, w in stated.items():
            if w == "auto":
                raise ValueError(f"image.weights: {arch}: `auto` is gone (it gave ImageNet weights online and random "
                                 "ones offline under the same params); state imagenet or random")
            if w not in WEIGHT_KEYWORDS and not Path(w).is_file():
                raise ValueError(f"image.weights: {arch}: expected one of {', '.join(WEIGHT_KEYWORDS)} or the path of "
                                 f"a state-dict file, got {w!r} (no such file)")
        return self


class RfParams(_Strict):
    n_estimators: PosInt
    max_depth: Optional[PosInt]
    min_samples_leaf: PosInt
    max_features: Annotated[float, Field(gt=0, le=1)]
    max_rows: Optional[PosInt]  # fit on a seeded subsample of at most this many train rows (null: all)
    max_samples: Optional[Annotated[float, Field(gt=0, le=1)]]  # each tree's bootstrap draws this share of the rows (null: all)


class SgdParams(_Strict):
    alpha: Annotated[float, Field(ge=0)]
    max_iter: PosInt
    tol: Annotated[float, Field(gt=0)]
    eta0: Annotated[float, Field(gt=0)]
    buffer_parts: PosInt  # window parts an epoch shuffles together (its shuffle buffer; it holds twice this many)


class StateParams(_Strict):
    compare: Annotated[list[Regressor], Field(min_length=1)]
    regressor: Regressor  # the headline pair's (must be in compare)
    rf: RfParams
    sgd: SgdParams

    @model_validator(mode="after")
    def _check(self):
        """The headline's regressor is one of those compared, each compared once."""
        _unique("state.compare", self.compare)
        _member("state.regressor", self.regressor, self.compare, "state.compare")
        return self


FUSION_STRATEGIES = ("late", "early", "hybrid", "stack_state", "late_language", "early_language")  # dmlram.models.fusion documents each
LANGUAGE_STRATEGIES = ("late_language", "early_language")  # those reading the instruction
TEXT_ENCODERS = ("minilm",)  # dmlram.features.text.TEXT_ENCODERS holds each one's spec (checked against this)
TEXT_RANDOM_SUFFIX = "_random"  # a text encoder's random-weight twin, and a language strategy fitted on its embeddings


class FusionParams(TrainingParams):
    compare: Annotated[list[Literal[FUSION_STRATEGIES]], Field(min_length=1)]
    hidden: PosInt  # early fusion's layer width
    projection: PosInt  # hybrid: width of the embedding and state projections
    channels: PosInt
    kernel_size: PosInt

    @model_validator(mode="after")
    def _check(self):
        _unique("fusion.compare", self.compare)
        if "late" not in self.compare:
            raise ValueError("fusion.compare: must hold late, the paper's strategy (the headline and its export use it); "
                             f"got {self.compare}")
        return self


class LanguageParams(_Strict):
    # the frozen sentence encoder of the instructions (dmlram.features.text); its random-weight
    # twin `<encoder>_random` is embedded beside it (the ablation), so name the pre-trained one
    encoder: Literal[TEXT_ENCODERS]


class EndToEndParams(TrainingParams):
    # the end-to-end baseline (dmlram.models.end_to_end): off by default, it costs more than the
    # rest of a model row (tables and README say what, and how to turn it on)
    enabled: bool
    image_size: Annotated[int, Field(ge=16, le=256)]
    channels: Annotated[list[PosInt], Field(min_length=1)]
    hidden: PosInt
    shift: Annotated[int, Field(ge=0)]  # random-shift augmentation, pixels


class SpatialParams(TrainingParams):
    # the spatial variant of the image model (dmlram.models.spatial): the frozen backbone's
    # mid-level maps through a 1x1 convolution and a spatial softmax
    # whose maps: the headline's in the default, named (not "the headline's"), so that a headline
    # experiment (`-S image.backbone=vit`) does not also re-make the maps of another architecture
    backbone: Backbone
    keypoints: PosInt
    hidden: PosInt
    shift: Annotated[int, Field(ge=0)]  # random-shift augmentation while training, in map cells (a cell: 8 px)


MAX_LAYOUTS = 100_000  # perception.layouts: the layouts' own sim indices (dmlram.sources.layouts.LAYOUT_OFFSET)


class PerceptionParams(_Strict):
    # perceive, then act (dmlram.models.perception, perceive@D): a head on the frozen
    # spatial.backbone maps of an episode's first frame, taught on rendered layouts to say where
    # the named object and the target are (sim labels); the privileged control acts on its estimate
    layouts: Annotated[int, Field(ge=0, le=MAX_LAYOUTS)]  # 0: off
    camera: dict[str, str]  # per scene, the camera it reads (one of the scene's; a scene left out: the dataset's)
    keypoints: PosInt
    width: PosInt  # the two 3x3 convolutions' channels
    # what dmlram.models.training.fit reads (the head has no dropout)
    lr: Annotated[float, Field(gt=0)]
    weight_decay: Annotated[float, Field(ge=0)]
    epochs: PosInt
    patience: PosInt
    batch_size: PosInt

    @model_validator(mode="after")
    def _check_cameras(self):
        for scene, camera in self.camera.items():
            if scene not in CAMERAS:
                raise ValueError(f"perception.camera.{scene}: no such scene; the scenes are {', '.join(CAMERAS)}")
            try:
                camera_of(scene, camera)
            except ValueError as exc:
                raise ValueError(f"perception.{exc}") from None
        return self


class EvaluateParams(_Strict):
    bootstrap: PosInt
    # no `ci`: every interval is 95% (the metric keys say ci95, and each test is at the 5% level
    # to match; dmlram.evaluation.metrics.CI_LEVEL)


class RolloutParams(_Strict):
    # initial conditions no episode of any split used (sim episode indices from
    # dmlram.analysis.rollout.conditions.FRESH_OFFSET on), every policy on the same ones; 0: none
    fresh_conditions: Annotated[int, Field(ge=0, le=10_000)]


CONTROLLERS = REGRESSORS + ("mlp",)  # the privileged control's heads (dmlram.models.privileged.make_controller)


class MlpParams(_Strict):
    # scikit-learn's MLPRegressor on standardised inputs, stopping early on a tenth of its rows
    hidden: Annotated[list[PosInt], Field(min_length=1)]
    alpha: Annotated[float, Field(ge=0)]
    lr: Annotated[float, Field(gt=0)]
    max_iter: PosInt
    patience: PosInt


class PrivilegedParams(_Strict):
    # the privileged control (dmlram.models.privileged: train_privileged@D, dagger@D), which
    # perceive, then act also drives: per scene, its head (a scene left out: state.regressor's)
    regressor: dict[str, Literal[CONTROLLERS]]
    mlp: MlpParams

    @model_validator(mode="after")
    def _check_scenes(self):
        for scene in self.regressor:
            if scene not in CAMERAS:
                raise ValueError(f"privileged.regressor.{scene}: no such scene; the scenes are {', '.join(CAMERAS)}")
        return self


MAX_DAGGER_CONDITIONS = 10_000  # a round's own sim indices (dmlram.analysis.rollout.dagger.ROUND_STRIDE)


class DaggerParams(_Strict):
    # DAgger rounds of the privileged control (dagger@D) and of the spatial variant
    # (dagger_spatial@D): roll it out from `conditions` initial conditions of their own, label the
    # states it met with the corrective expert, refit on the demonstrations and every label so
    # far; 0: off
    rounds: Annotated[int, Field(ge=0, le=20)]
    conditions: Annotated[int, Field(gt=0, le=MAX_DAGGER_CONDITIONS)]
    # round r's steps are the expert's with probability beta ** (r - 1) (round 1: all of them)
    beta: Annotated[float, Field(ge=0.0, le=1.0)]
    # the spatial variant's rounds too (dagger_spatial@D; off by default: see params.yaml)
    spatial: bool


class Params(_Strict):
    seed: int
    # training replicates of every trained model (replicate_seed); the
    # intervals resample them with the test episodes
    seeds: Annotated[int, Field(gt=0, le=100)]
    datasets: Annotated[list[str], Field(min_length=1)]
    data: DataParams
    window: WindowParams
    image: ImageParams
    state: StateParams
    fusion: FusionParams
    end_to_end: EndToEndParams
    language: LanguageParams
    spatial: SpatialParams
    evaluate: EvaluateParams
    rollout: RolloutParams
    dagger: DaggerParams
    perception: PerceptionParams
    privileged: PrivilegedParams

    @model_validator(mode="after")
    def _check(self):
        _unique("datasets", self.datasets)
        entries = self.data.entries
        for name in entries:
            if not DATASET_NAME.match(name):
                raise ValueError(f"data.{name}: dataset names may hold only letters, digits and _")
        for name in self.datasets:
            _member("datasets", name, list(entries), "the entries under data")
        arch = backbone_architecture(self.spatial.backbone)[0]
        if isinstance(self.image.weights, dict) and arch not in self.image.weights:
            raise ValueError(f"image.weights: has no entry for {arch} (spatial.backbone {self.spatial.backbone} reads its maps); "
                             f"add `{arch}: imagenet` or `{arch}: random`")
        return self

    def controller(self, cfg) -> str:
        """The privileged control's head for dataset `cfg` (a sim one): its scene's, else state.regressor."""
        return self.privileged.regressor.get(getattr(cfg, "scene", None), self.state.regressor)

    def dataset(self, name: str) -> SimData | RldsData:
        entries = self.data.entries
        if name not in entries:
            raise ParamsError(
                f"dataset {name!r} has no entry under data in params.yaml; "
                f"defined: {', '.join(entries) or 'none'}"
            )
        return entries[name]


def _allowed_keys(loc: tuple) -> list[str]:
    """The keys a model at `loc` accepts, for the 'unknown key' message."""
    model: Any = Params
    for part in loc[:-1]:
        if isinstance(part, int):
            continue
        field = getattr(model, "model_fields", {}).get(part)
        if field is None:
            if model is DataParams:  # a dataset entry: either kind
                return sorted(set(SimData.model_fields) | set(RldsData.model_fields))
            return []
        model = field.annotation
    return list(getattr(model, "model_fields", {}))


def _describe(err: dict) -> str:
    # drop the union-member tags pydantic puts in locations ("sim", "constrained-int", "dict[...]")
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and (p in ("sim", "rlds") or "-" in p or "[" in p)))
    key = ".".join(str(p) for p in loc) or "params"
    kind, ctx, value = err["type"], err.get("ctx", {}), err.get("input")
    if kind == "extra_forbidden":
        allowed = _allowed_keys(loc)
        return f"{key}: unknown key; allowed here: {', '.join(allowed)}"
    if kind == "missing":
        return f"{key}: required key is missing"
    if kind == "value_error":
        return str(ctx.get("error", err["msg"]))
    if kind == "greater_than" and ctx.get("gt") == 0 and isinstance(value, int):
        return f"{key}: expected a positive integer, got {value!r}"
    if kind == "greater_than_equal" and ctx.get("ge") == MIN_IMAGE_PX and isinstance(value, int):
        return (f"{key}: expected at least {MIN_IMAGE_PX} px, got {value!r}: smaller frames carry too little "
                f"for a pre-trained backbone to mean anything")
    if kind == "literal_error" and key in _KNOWN_LISTS:
        where = _KNOWN_LISTS[key]
        return (f"{key}: {value!r} is not one this project knows (expected one of {ctx.get('expected')}); "
                f"one that is must also be in {where}: add it there too (`-S '{where}=[...]'`)")
    if kind == "literal_error":
        return f"{key}: expected one of {ctx.get('expected')}, got {value!r}"
    if kind == "union_tag_invalid":
        field = ctx.get("discriminator", "source").strip(chr(39))
        return f"{key}.{field}: expected one of {ctx.get('expected_tags')}, got {ctx.get('tag')!r}"
    if kind == "union_tag_not_found":
        return f"{key}.source: required key is missing (one of 'sim', 'rlds')"
    return f"{key}: {err['msg'][0].lower()}{err['msg'][1:]}, got {value!r}"


# the headline's keys, and the list each must also be in
_KNOWN_LISTS = {"image.backbone": "image.compare", "state.regressor": "state.compare"}


def validate_params(raw: Any, origin: str = "params.yaml") -> Params:
    if not isinstance(raw, dict):
        raise ParamsError(f"{origin}: expected a mapping of keys at the top level, got {type(raw).__name__}")
    try:
        return Params.model_validate(raw)
    except ValidationError as exc:
        errors = exc.errors()
        more = f" (and {len(errors) - 1} more problem(s))" if len(errors) > 1 else ""
        raise ParamsError(f"{origin}: {_describe(errors[0])}{more}") from None


def load_params(path: str | Path = "params.yaml") -> Params:
    path = Path(path)
    if not path.is_file():
        raise ParamsError(f"{path}: not found; run the stage from the project root, where params.yaml is")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ParamsError(f"{path}: not valid YAML: {exc}".replace("\n", " ")) from None
    return validate_params(raw, str(path))
