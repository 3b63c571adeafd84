"""Sub-commands of the ``clipfields`` CLI (see :mod:`clipfields.cli`)."""
