"""clipfields: a semantic spatial memory for robots (CLIP-Fields, Shafiullah et al., 2022).

Data flow: capture readers (:mod:`clipfields.io`) -> :class:`~clipfields.frame.Frame` ->
labelled point dataset (:mod:`clipfields.dataset`) -> field + training (:mod:`clipfields.field`,
:mod:`clipfields.train`) -> memory and queries (:mod:`clipfields.memory`) -> CLI, server, viewer.
"""

from clipfields._version import __version__
from clipfields.errors import ClipFieldsError
from clipfields.frame import Frame

__all__ = ["ClipFieldsError", "Frame", "__version__", "load"]


def load(run_dir, **kwargs):
    """Load a trained run folder as a queryable memory (see :mod:`clipfields.memory`)."""
    # Lazy: memory pulls in torch and the whole stack; `import clipfields` (and the CLI, which
    # reads the version) stays light until a memory is loaded.
    from clipfields.memory import load as _load

    return _load(run_dir, **kwargs)
