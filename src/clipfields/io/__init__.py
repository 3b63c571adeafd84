"""Capture readers: one module per format, all yielding :class:`clipfields.frame.Frame`.

Use :func:`open_capture` (auto-detects the format) rather than the reader classes directly.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from clipfields.errors import CaptureError
from clipfields.io.base import Capture, CaptureOptions, FormatSpec, validate_frame

FORMATS: dict[str, FormatSpec] = {}


def register(spec: FormatSpec) -> FormatSpec:
    """Add a format to the registry (used by each reader module at import)."""
    FORMATS[spec.name] = spec
    spec.reader.format = spec.name
    return spec


def detect_format(path: str | Path) -> str:
    """Name of the registered format that recognises ``path``.

    Raises:
        CaptureError: if the path does not exist, or no format or several formats match (the
            message names the capture and the formats; ``open_capture(format=...)`` picks one).
    """
    path = Path(path)
    if not path.exists():
        raise CaptureError("capture not found (no such file or folder)", path)
    hits = [name for name, spec in FORMATS.items() if spec.detect(path)]
    if not hits:
        raise CaptureError(
            "unrecognised capture layout; name its format (open_capture(format=...)), one of: "
            + ", ".join(FORMATS),
            path,
        )
    if len(hits) > 1:
        raise CaptureError(
            f"several formats match ({', '.join(hits)}); name the format "
            "(open_capture(format=...))",
            path,
        )
    return hits[0]


def open_capture(
    path: str | Path, format: str | None = None, options: CaptureOptions | None = None, **kw
) -> Capture:
    """Open a capture for streaming.

    Args:
        path: capture folder or file.
        format: a name from :data:`FORMATS`; None auto-detects.
        options: a :class:`CaptureOptions`; or pass its fields as keyword arguments.
    """
    if options is None:
        options = CaptureOptions(**kw)
    elif kw:
        raise TypeError("pass either options or keyword options, not both")
    path = Path(path)
    name = format or detect_format(path)
    if name not in FORMATS:
        raise CaptureError(f"unknown format {name!r}; known: {', '.join(FORMATS)}", path)
    if not path.exists():
        raise CaptureError("capture not found (no such file or folder)", path)
    return FORMATS[name].reader(path, options)


# Reader modules register themselves on import, in this order, which is the detection order:
# more specific layouts first (an explicit manifest beats any guess; 7-Scenes' frame-* files
# come last since other layouts can contain such files too). A loop, not import statements, so
# that import sorting cannot change the order.
READER_MODULES = ("manifest", "record3d", "apc", "scannet", "replica", "tum", "sevenscenes")
for _name in READER_MODULES:
    importlib.import_module(f"clipfields.io.{_name}")

__all__ = [
    "FORMATS",
    "Capture",
    "CaptureOptions",
    "FormatSpec",
    "detect_format",
    "open_capture",
    "register",
    "validate_frame",
]
