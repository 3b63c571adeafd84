"""The room-scale labelled apartment for tests: :mod:`clipfields.bench.apartment` (the
benchmark builds it too, so it lives in the package). ``python tests/scenes/apartment.py OUT
[--frames N] [--width W] [--height H] [--seed S]`` writes one."""

from __future__ import annotations

from clipfields.bench.apartment import (  # noqa: F401
    APARTMENT_CLASSES,
    OBJECT_CLASSES,
    STRUCTURE,
    Apartment,
    build_apartment,
    look_pose,
    main,
    make_K,
    render_view,
    trajectory,
    write_apartment,
)

if __name__ == "__main__":
    raise SystemExit(main())
