"""``clipfields view RUN_DIR``: the web viewer (a 3D point cloud coloured by query scores),
served by the query server; prints the page's URL."""

from __future__ import annotations

from clipfields.commands import serve as _serve
from clipfields.server import resolve_token

HELP = "open a trained run in the web viewer (starts the server and prints the viewer's URL)"
FLAGS = _serve.FLAGS  # the same options


def add_arguments(p) -> None:
    """Same options as ``clipfields serve`` (default port 8080)."""
    _serve.add_arguments(p)
    p.set_defaults(port=8080)


def run(args) -> int:
    """Serve ``args.run_dir`` and print ``viewer: URL`` (with ``#token=...`` when one is set)."""
    from urllib.parse import quote

    token = resolve_token(args.token)

    def announce(url: str) -> None:
        page = f"{url}viewer/" + (f"#token={quote(token, safe='')}" if token else "")
        print(f"clipfields: viewer at {page}", flush=True)

    return _serve.start(args, announce)
