"""The package version, in a module of its own so that any layer can read it.

``clipfields/__init__.py`` is the public facade (it re-exports :func:`clipfields.load`, which
reaches the memory layer), so modules below the interfaces import the version from here, not
from the package.
"""

__version__ = "0.1.0"
