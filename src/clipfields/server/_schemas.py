"""The pydantic models of the HTTP API: request bodies (:class:`QueryRequest`,
:class:`GotoRequest`, :class:`SegmentRequest`, ...), the field types they share (``Pose``,
``Intrinsics``, ``Labels``) and the response models the OpenAPI schema documents
(:class:`QueryResponse`, :class:`SegmentResponse`, ...). Requests forbid unknown fields."""

from __future__ import annotations

from itertools import islice
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, field_validator, model_validator

from clipfields.server._limits import (
    MAX_DEPTH_M,
    MAX_JSON_SIDE,
    MAX_LABELS,
    MAX_TEXT_CHARS,
    MAX_TOP_K,
    UNKNOWN_FIELDS_NAMED,
)

# --------------------------------------------------------------------------- request models


def _short(key, limit: int = 40) -> str:
    """``repr(key)``, cut to ``limit`` characters (a key may be megabytes long)."""
    r = repr(key[: limit + 1] if isinstance(key, str) else key)
    return r if len(r) <= limit else r[: limit - 3] + "..."


class _Strict(BaseModel):
    """A request model that forbids unknown fields, refused with one error naming the first
    few (a body of 200k unknown keys is one error, found in one set difference, instead of
    200k errors built and formatted)."""

    model_config = ConfigDict(extra="forbid")

    @model_validator(mode="before")
    @classmethod
    def _no_unknown_fields(cls, data):
        if isinstance(data, dict) and len(data) > 0:
            unknown = data.keys() - cls.model_fields.keys()
            if unknown:
                first = list(islice((k for k in data if k in unknown), UNKNOWN_FIELDS_NAMED))
                more = len(unknown) - len(first)
                raise ValueError(
                    "unknown fields "
                    + ", ".join(_short(k) for k in first)
                    + (f" and {more} more" if more else "")
                    + f" (it takes {', '.join(cls.model_fields)})"
                )
        return data


QueryText = Annotated[
    str,
    Field(
        min_length=1,
        max_length=MAX_TEXT_CHARS,
        description="What to look for, e.g. 'tissue box'.",
        examples=["tissue box"],
    ),
]


def _clean_text(v: str) -> str:
    v = v.strip()
    if not v:
        raise ValueError("text is empty (or only whitespace)")
    if "\x00" in v:
        raise ValueError("text contains a NUL character")
    return v


class QueryRequest(_Strict):
    """A "where is X" query."""

    text: QueryText
    mode: Literal["semantic", "visual", "both"] = Field(
        "semantic",
        description="semantic: the Sentence-BERT head; visual: the CLIP head; both: their sum.",
    )
    top_k: int = Field(5, ge=1, le=MAX_TOP_K, description="How many top points to return.")

    _text = field_validator("text")(_clean_text)


class ScoresRequest(_Strict):
    """A query whose per-point scores the viewer draws."""

    text: QueryText
    mode: Literal["semantic", "visual", "both"] = "semantic"

    _text = field_validator("text")(_clean_text)


class GotoRequest(_Strict):
    """Where should the robot go to look at ``text`` (or at the point ``xyz``)?"""

    text: QueryText | None = None
    xyz: Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)] | None = Field(
        None, description="A world point [x, y, z] in metres, instead of a text."
    )
    mode: Literal["semantic", "visual", "both"] = Field(
        "semantic", description="How a text target is queried."
    )
    up: Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)] | None = Field(
        None, description="The world's up vector; default: estimated from the scene."
    )

    @field_validator("text")
    @classmethod
    def _t(cls, v):
        return None if v is None else _clean_text(v)

    @model_validator(mode="after")
    def _one(self):
        if (self.text is None) == (self.xyz is None):
            raise ValueError("give exactly one of 'text' or 'xyz'")
        return self


Row4 = Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)]
Row3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Pose = Annotated[
    list[Row4],
    Field(
        min_length=4,
        max_length=4,
        description="Camera-to-world [4][4], OpenCV axes (x right, y down, z forward).",
    ),
]
Intrinsics = Annotated[
    list[Row3], Field(min_length=3, max_length=3, description="Pinhole [3][3] in pixels.")
]
Label = Annotated[str, Field(min_length=1, max_length=MAX_TEXT_CHARS)]
Labels = Annotated[list[Label], Field(min_length=1, max_length=MAX_LABELS)] | None
DepthValue = Annotated[float, Field(ge=0.0, le=MAX_DEPTH_M, allow_inf_nan=False)]


class SegmentRequest(_Strict):
    """Segment a depth frame: which label does each pixel's 3D point get?"""

    depth: Annotated[
        list[Annotated[list[DepthValue], Field(min_length=1, max_length=MAX_JSON_SIDE)]],
        Field(
            min_length=1,
            max_length=MAX_JSON_SIDE,
            description="Depth [H][W] in metres; 0 marks an invalid pixel.",
        ),
    ]
    pose: Pose
    intrinsics: Intrinsics
    labels: Labels = Field(
        None, description="Labels to choose from (default: the run's vocabulary)."
    )

    @field_validator("depth")
    @classmethod
    def _rect(cls, v):
        w = len(v[0])
        for i, row in enumerate(v):
            if len(row) != w:
                raise ValueError(
                    f"depth is not rectangular: row 0 has {w} values, row {i} {len(row)}"
                )
        return v

    @field_validator("labels")
    @classmethod
    def _labels(cls, v):
        return None if v is None else [_clean_text(s) for s in v]


# --------------------------------------------------------------------------- response models


class PointScore(BaseModel):
    """One scored world point: position (m, world frame), score, row in the scene cloud."""

    xyz: list[float]
    score: float | None
    index: int


class ObjectBox(BaseModel):
    """An axis-aligned 3D box (metres, world frame)."""

    min: list[float]
    max: list[float]


class QueryObject(BaseModel):
    """One scene object ranked for a query (:mod:`clipfields.objects`)."""

    model_config = ConfigDict(extra="allow")
    id: int
    label: str
    score: float | None = Field(description="Mean cosine of its points to its label.")
    centroid: list[float] = Field(description="[x, y, z] in metres, world frame.")
    box: ObjectBox
    point_count: int
    background: bool = False
    query_score: float | None = Field(None, description="Mean query score of its points.")
    relative_score: float | None = Field(
        None, description="Mean semantic query score / the object's own score."
    )
    best_point: PointScore | None = Field(None, description="Its best-scoring point.")
    first_seen: int | None = Field(
        None, description="The capture its points were first seen in (0: the run's own)."
    )
    last_seen: int | None = Field(
        None, description="The capture its points were last seen in (k: the run's k-th update)."
    )


class QueryResponse(BaseModel):
    """The answer to ``/query``: the best point and the top ``k``."""

    model_config = ConfigDict(extra="allow")
    query: str
    mode: str
    best: list[float] = Field(
        description="[x, y, z] in metres, world frame: the best point inside the best object."
    )
    score: float | None
    top_k: list[PointScore] = Field(description="Spatially distinct answers, best first.")
    found: bool | None = Field(
        None, description="Whether what the query asks for is in the scene (calibrated rule)."
    )
    found_rule: dict[str, Any] | None = Field(None, description="The found rule's evidence.")
    seen_gone: dict[str, Any] | None = Field(
        None,
        description="Not found, but seen before and carved away by a later capture: its label, "
        "last place (xyz, metres), last_seen and gone_in (capture numbers).",
    )
    objects: list[QueryObject] = Field(
        default_factory=list, description="Distinct scene objects, best first."
    )


class InfoResponse(BaseModel):
    """Run metadata (``/info``)."""

    model_config = ConfigDict(extra="allow")
    version: str
    run: str
    vocabulary: list[str]
    encoders: dict[str, Any]
    visual: bool
    modes: list[str]
    bounds: list[list[float]] | None
    point_count: int
    viewer_point_count: int


class ObserveResponse(BaseModel):
    """What ``/observe`` did (:class:`clipfields.update.UpdateResult`): the memory served now
    is the updated one."""

    update: int = Field(description="The update's number (1: the run's first).")
    seen: int = Field(description="Scene points of the previous memory seen again.")
    carved: int = Field(description="Scene points carved away (seen through, not seen).")
    kept: int = Field(description="Scene points kept (seen again or out of view).")
    added: int = Field(description="New scene points from the frames.")
    relabelled: int = Field(description="Old labelled points that took the frames' label.")
    new_labels: list[str] = Field(description="Labels the vocabulary gained.")
    steps: int = Field(description="Fine-tuning steps.")
    seconds: float = Field(
        description="Wall time (s): the upload checked, the update, the memory reloaded."
    )
    point_count: int = Field(description="Scene points of the memory served now.")


class SegmentResponse(BaseModel):
    """Per-pixel label ids (``ids[v][u]`` indexes ``labels``) of a segmented frame."""

    model_config = ConfigDict(extra="allow")
    labels: list[str] = Field(description="The label names the ids index.")
    ids: list[list[int]] = Field(description="[H][W] label ids; -1 where a pixel has no depth.")
    height: int
    width: int
    method: str | None = None
    instance: list[list[int]] | None = Field(
        None, description="[H][W] instance ids (-1 none) when the run has an instance head."
    )


class _SegmentView(_Strict):
    """:class:`SegmentRequest` without its depth (checked with numpy instead)."""

    pose: Pose
    intrinsics: Intrinsics
    labels: Labels = None

    _labels = field_validator("labels")(
        lambda v: None if v is None else [_clean_text(s) for s in v]
    )
