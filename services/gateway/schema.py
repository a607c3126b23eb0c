"""Typed, ranged schemas of what a job submission may set: every pipeline config field (hoi.amodal.pipeline.
PipelineConfig), every 3D reconstruction field (hoi.splat.reconstruction.ReconConfig) and chunk_size.

Strict: "no" is not a boolean, "7" is not an integer, NaN is not a number, and an unknown field is refused, so a
field added to the core's configs can't be set through the service until it has an entry here (a test checks that
every field has one). Upper bounds that decide how much work a job can cause are settings (HOI_MAX_WINDOW, ...).
"""
from __future__ import annotations

from dataclasses import MISSING, fields
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError

from hoi.amodal.fusion_attention import MODES as ATTENTION_MODES
from hoi.amodal.pipeline import PipelineConfig
from hoi.contract import InputError
from hoi.splat.reconstruction import ReconConfig

from ..settings import settings


def _at_most(setting: str):
    """An upper bound read from the settings when a request is checked (tests and operators change them)."""
    def check(v):
        bound = getattr(settings(), setting)
        if v > bound:
            raise ValueError(f"{v} is over the limit of {bound} (HOI_{setting.upper()} = {bound})")
        return v
    return AfterValidator(check)


def _default(cls, name: str):
    """The core's default; None for a name the core does not have (the completeness test then fails, and the core
    refuses the field if a request sets it)."""
    f = {f.name: f for f in fields(cls)}.get(name)
    if f is None:
        return None
    return f.default if f.default is not MISSING else f.default_factory()


_STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
Backend = Annotated[str, Field(min_length=1, max_length=1024, description="a backend name, or KIND:PATH")]


class PipelineFields(BaseModel):
    model_config = _STRICT
    d = lambda name: _default(PipelineConfig, name)  # noqa: E731

    window: Annotated[int, Field(ge=1), _at_most("max_window")] = Field(d("window"), description="n: frames on "
                                                                        "each side of t (HOI_MAX_WINDOW)")
    flow: Backend = d("flow")
    motion: Literal["target", "rigid", "flow"] = d("motion")
    warping: bool = d("warping")
    attention: Literal[tuple(ATTENTION_MODES)] = d("attention")
    encoder: Backend = d("encoder")
    completer: Backend = d("completer")
    masks: Literal["estimated", "gt"] = d("masks")
    projection: Literal["auto", "temporal"] = d("projection")
    completion_region: Literal["occlusion", "occluder"] = d("completion_region")
    occluder_dilation: Annotated[int, Field(ge=0), _at_most("max_dilation")] = Field(
        d("occluder_dilation"), description="pixels (HOI_MAX_DILATION)")
    fb_check: bool = d("fb_check")
    roi_margin: int = Field(d("roi_margin"), ge=0, le=1024, description="pixels around the target's box")
    memory: bool = Field(d("memory"), description="the clip's shape memory")
    del d


class LearningRates(BaseModel):
    model_config = _STRICT
    d = _default(ReconConfig, "lr")

    means: float = Field(d["means"], gt=0, le=1)
    log_scales: float = Field(d["log_scales"], gt=0, le=1)
    quats: float = Field(d["quats"], gt=0, le=1)
    logit_opacity: float = Field(d["logit_opacity"], gt=0, le=1)
    sh_dc: float = Field(d["sh_dc"], gt=0, le=1)
    sh_rest: float = Field(d["sh_rest"], gt=0, le=1)
    del d


class ReconFields(BaseModel):
    model_config = _STRICT
    d = lambda name: _default(ReconConfig, name)  # noqa: E731

    sample_fps: float = Field(d("sample_fps"), ge=0, le=1000, description="0: every frame")
    min_views: int = Field(d("min_views"), ge=1, le=1000)
    max_views: int = Field(d("max_views"), ge=1, le=1000)
    crop: Annotated[int, Field(ge=16), _at_most("max_recon_crop")] = Field(d("crop"), description="HOI_MAX_RECON_CROP")
    iterations: Annotated[int, Field(ge=1), _at_most("max_recon_iterations")] = Field(
        d("iterations"), description="HOI_MAX_RECON_ITERATIONS")
    sh_degree: int = Field(d("sh_degree"), ge=0, le=3)
    lambda_ssim: float = Field(d("lambda_ssim"), ge=0, le=1)
    densify_from: int = Field(d("densify_from"), ge=0, le=10 ** 6)
    densify_every: int = Field(d("densify_every"), ge=1, le=10 ** 6)
    densify_until: float = Field(d("densify_until"), ge=0, le=1)
    grad_threshold: float = Field(d("grad_threshold"), gt=0, le=1)
    hull_points: int = Field(d("hull_points"), ge=10, le=100_000)  # visual_hull needs 10
    max_gaussians: int = Field(d("max_gaussians"), ge=1, le=100_000)
    rasterizer: Literal["auto", "torch", "gsplat"] = d("rasterizer")
    lr: LearningRates = Field(default_factory=LearningRates)
    del d


def _refusal(field_name: str, e: ValidationError) -> InputError:
    parts = []
    for err in e.errors()[:3]:
        loc = ".".join(str(p) for p in err["loc"])
        msg = err["msg"].removeprefix("Value error, ")
        got = f" = {err['input']!r:.60}" if "input" in err and err["type"] != "missing" else ""
        parts.append(f"'{loc}'{got}: {msg}" if loc and loc != field_name else f"{got.removeprefix(' = ')}: {msg}")
    return InputError(f"field {field_name!r}: " + "; ".join(parts))


def pipeline_fields(d: Any) -> dict:
    """The config fields a submission set, checked; InputError (a 422) naming the field otherwise."""
    if not isinstance(d, dict):
        raise InputError("field 'config': expected a JSON object of pipeline config fields")
    try:
        return PipelineFields.model_validate(d).model_dump(exclude_unset=True)
    except ValidationError as e:
        raise _refusal("config", e) from None


def recon_fields(d: Any) -> dict:
    """Every reconstruction field (the defaults where the submission set none), checked."""
    if not isinstance(d, dict):
        raise InputError("field 'reconstruction': expected a JSON object of fields, or false")
    try:
        out = ReconFields.model_validate(d).model_dump()
    except ValidationError as e:
        raise _refusal("reconstruction", e) from None
    if out["min_views"] > out["max_views"]:
        raise InputError("field 'reconstruction': min_views is over max_views")
    return out


class _Chunk(BaseModel):
    model_config = _STRICT
    chunk_size: Annotated[int, Field(ge=1), _at_most("max_chunk_size")]


def chunk_size(v: Any) -> int:
    """chunk_size from JSON (an integer) or a form field (its decimal text)."""
    if isinstance(v, str):
        # ASCII digits only: str.isdigit() takes "²", which int() then refuses (a 500)
        if not (v.strip().isascii() and v.strip().isdigit()) or len(v.strip()) > 100:
            raise InputError(f"field 'chunk_size' = {v[:40]!r}; expected an integer >= 1")
        v = int(v)
    try:
        return _Chunk(chunk_size=v).chunk_size
    except ValidationError as e:
        raise _refusal("chunk_size", e) from None
