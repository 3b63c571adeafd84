"""The room-scale labelled homes for tests: :mod:`benchmarks.apartment` (the benchmark
builds them too, so they live in the package). ``python tests/scenes/apartment.py OUT
[--layout K] [--frames N] [--width W] [--height H] [--seed S] [--queries FILE]`` writes one."""

from __future__ import annotations

from benchmarks.apartment import (  # noqa: F401
    ALL_CLASSES,
    ALL_OBJECT_CLASSES,
    APARTMENT_CLASSES,
    CALIBRATION_LAYOUTS,
    DISTRACTORS,
    HOMES_QUERY_BANK,
    LOOK_ALIKES,
    OBJECT_CLASSES,
    STRUCTURE,
    TEST_LAYOUTS,
    Apartment,
    build_apartment,
    home_queries,
    home_split,
    instance_visibility,
    load_home_bank,
    look_pose,
    main,
    make_K,
    render_view,
    trajectory,
    write_apartment,
    write_home_queries,
)

if __name__ == "__main__":
    raise SystemExit(main())
