"""The one place that knows what params.yaml may contain.

Every stage calls `load_params()` first; a wrong key, type or value stops it with one line that
names the key, the value and what is allowed, before any expensive work.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .errors import ParamsError

BACKBONES = ("vgg16", "resnet", "vit")
REGRESSORS = ("rf", "sgd")
Backbone = Literal["vgg16", "resnet", "vit"]
Regressor = Literal["rf", "sgd"]
WEIGHT_KEYWORDS = ("auto", "imagenet", "random")
PosInt = Annotated[int, Field(gt=0)]
Fraction = Annotated[float, Field(gt=0, lt=1)]
DATASET_NAME = re.compile(r"^[A-Za-z0-9_]+$")


def _unique(key: str, values: list) -> None:
    dup = sorted({v for v in values if values.count(v) > 1})
    if dup:
        raise ValueError(f"{key}: each entry may appear once, {dup} repeats")


def _member(key: str, value, allowed, where: str) -> None:
    if value not in allowed:
        raise ValueError(f"{key}: {value!r} is not in {where} {list(allowed)}; add it there or pick one of those")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class SimData(_Strict):
    """A PyBullet scene (see dmlram.sources.sim)."""

    source: Literal["sim"]
    scene: Literal["kuka", "bridge"]
    episodes: PosInt = 40
    max_steps: PosInt = 40
    image_size: PosInt = 224
    action_noise: Annotated[float, Field(ge=0)] = 0.1
    seed: int = 0


class RldsData(_Strict):
    """An RLDS dataset read with TFDS (see dmlram.sources.rlds)."""

    source: Literal["rlds"]
    path: str
    layout: Literal["auto", "bridge_dataset", "oxe_bridge", "oxe_kuka"] = "auto"
    splits: Annotated[list[str], Field(min_length=1)] = ["train"]
    max_episodes: PosInt = 100
    camera: Optional[str] = None
    image_size: Optional[PosInt] = None
    resize: Literal["pad", "crop"] = "pad"


DatasetConfig = Annotated[Union[SimData, RldsData], Field(discriminator="source")]


class DataParams(BaseModel):
    # every key but on_bad_episode is a dataset entry, validated as DatasetConfig
    model_config = ConfigDict(extra="allow", strict=True, frozen=True)
    __pydantic_extra__: dict[str, DatasetConfig] = Field(init=False)
    on_bad_episode: Literal["drop", "fail"] = "drop"

    @property
    def entries(self) -> dict[str, Any]:
        return dict(self.__pydantic_extra__ or {})


class WindowParams(_Strict):
    state_history: PosInt = 3
    val_fraction: Fraction = 0.15
    test_fraction: Fraction = 0.2
    folds: Annotated[int, Field(ge=2)] = 5


class HeadParams(_Strict):
    hidden: PosInt = 256
    dropout: Annotated[float, Field(ge=0, lt=1)] = 0.1
    lr: Annotated[float, Field(gt=0)] = 0.001
    weight_decay: Annotated[float, Field(ge=0)] = 0.0001
    epochs: PosInt = 200
    patience: PosInt = 15
    batch_size: PosInt = 256


class ImageParams(_Strict):
    compare: Annotated[list[Backbone], Field(min_length=1)] = list(BACKBONES)
    backbone: Backbone = "vgg16"
    weights: str = "auto"
    precision: Literal["auto", "fp32", "bf16"] = "auto"
    device: Literal["auto", "cpu", "cuda"] = "auto"
    input_size: Optional[PosInt] = 64
    batch_size: PosInt = 32
    head: HeadParams = HeadParams()

    @model_validator(mode="after")
    def _check(self):
        _unique("image.compare", self.compare)
        _member("image.backbone", self.backbone, self.compare, "image.compare")
        if self.weights not in WEIGHT_KEYWORDS and not Path(self.weights).is_file():
            raise ValueError(
                f"image.weights: expected one of {', '.join(WEIGHT_KEYWORDS)} or the path of a "
                f"state-dict file, got {self.weights!r} (no such file)"
            )
        return self


class RfParams(_Strict):
    n_estimators: PosInt = 100
    max_depth: Optional[PosInt] = 12
    min_samples_leaf: PosInt = 2
    max_features: Annotated[float, Field(gt=0, le=1)] = 0.5


class SgdParams(_Strict):
    alpha: Annotated[float, Field(ge=0)] = 0.0001
    max_iter: PosInt = 1000
    tol: Annotated[float, Field(gt=0)] = 0.0001
    eta0: Annotated[float, Field(gt=0)] = 0.01


class StateParams(_Strict):
    compare: Annotated[list[Regressor], Field(min_length=1)] = list(REGRESSORS)
    regressor: Regressor = "rf"
    rf: RfParams = RfParams()
    sgd: SgdParams = SgdParams()

    @model_validator(mode="after")
    def _check(self):
        _unique("state.compare", self.compare)
        _member("state.regressor", self.regressor, self.compare, "state.compare")
        return self


class FusionParams(_Strict):
    channels: PosInt = 16
    kernel_size: PosInt = 3
    lr: Annotated[float, Field(gt=0)] = 0.003
    weight_decay: Annotated[float, Field(ge=0)] = 0.0001
    epochs: PosInt = 300
    patience: PosInt = 20
    batch_size: PosInt = 256


class EvaluateParams(_Strict):
    bootstrap: PosInt = 1000
    ci: Fraction = 0.95


class Params(_Strict):
    seed: int = 0
    datasets: Annotated[list[str], Field(min_length=1)]
    data: DataParams
    window: WindowParams = WindowParams()
    image: ImageParams = ImageParams()
    state: StateParams = StateParams()
    fusion: FusionParams = FusionParams()
    evaluate: EvaluateParams = EvaluateParams()

    @model_validator(mode="after")
    def _check(self):
        _unique("datasets", self.datasets)
        entries = self.data.entries
        for name in entries:
            if not DATASET_NAME.match(name):
                raise ValueError(f"data.{name}: dataset names may hold only letters, digits and _")
        for name in self.datasets:
            _member("datasets", name, list(entries), "the entries under data")
        return self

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
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p in ("sim", "rlds")))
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
    if kind == "literal_error":
        return f"{key}: expected one of {ctx.get('expected')}, got {value!r}"
    if kind == "union_tag_invalid":
        return f"{key}.{ctx.get('discriminator', 'source').strip(chr(39))}: expected one of {ctx.get('expected_tags')}, got {ctx.get('tag')!r}"
    if kind == "union_tag_not_found":
        return f"{key}.source: required key is missing (one of 'sim', 'rlds')"
    return f"{key}: {err['msg'][0].lower()}{err['msg'][1:]}, got {value!r}"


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
