"""Schemathesis fuzzing of the query server against its own OpenAPI schema: schema-valid and
schema-violating requests (positive and negative generation) to every operation of a server
over a real run; no response may be a 5xx, and every 4xx carries a message.

Bounded: ``FUZZ_EXAMPLES`` examples per operation and mode (deterministic: derandomized), sent
in-process through the ASGI app (no network at all).
"""

from __future__ import annotations

import collections
import sys

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode

from clipfields.server import create_app, prepare_memory

FUZZ_EXAMPLES = 25
STATUS = collections.Counter()
OPERATIONS = collections.Counter()


@pytest.fixture(scope="module")
def fuzz_schema(demo_run_dir):
    import clipfields

    run = demo_run_dir
    app = create_app(prepare_memory(clipfields.load(run, progress=False)), run_name="fuzz")
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    schema.config.generation.update(max_examples=FUZZ_EXAMPLES)
    yield schema
    total = sum(STATUS.values())
    print(
        f"\nfuzz: {total} requests over {len(OPERATIONS)} operations, "
        f"statuses {dict(sorted(STATUS.items()))}",
        file=sys.stderr,
    )


#: Every operation of the schema (checked below, so a new endpoint cannot go unfuzzed).
OPERATION_LIST = [
    ("GET", "/health"),
    ("GET", "/info"),
    ("POST", "/query"),
    ("POST", "/goto"),
    ("POST", "/segment"),
    ("POST", "/segment/upload"),
    ("POST", "/localize"),
    ("POST", "/observe"),
    ("GET", "/viewer/points"),
    ("POST", "/viewer/scores"),
    ("GET", "/viewer/objects"),
]


def test_the_fuzzed_operations_are_all_of_the_schema(clip_schema):
    ops = sorted((r.ok().method.upper(), r.ok().path) for r in clip_schema.get_all_operations())
    assert ops == sorted(OPERATION_LIST)


#: Operations that take no input have no schema-violating request to generate.
NO_INPUT = {("GET", "/health"), ("GET", "/info"), ("GET", "/viewer/points"),
            ("GET", "/viewer/objects")}  # fmt: skip
CASES = [(m, p, "positive") for m, p in OPERATION_LIST] + [
    (m, p, "negative") for m, p in OPERATION_LIST if (m, p) not in NO_INPUT
]


@pytest.mark.slow
@pytest.mark.parametrize("method, path, mode", CASES)
def test_no_5xx_and_4xx_have_a_message(fuzz_schema, method, path, mode):
    _fuzz(fuzz_schema, method, path, mode)


def _fuzz(schema, method, path, mode):
    op = (
        schema[path][method].ok() if hasattr(schema[path][method], "ok") else (schema[path][method])
    )
    strategy = op.as_strategy(generation_mode=GenerationMode(mode))
    sent = []

    @settings(
        max_examples=FUZZ_EXAMPLES,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(case=strategy)
    def fuzz(case):
        response = case.call()
        sent.append(response.status_code)
        STATUS[response.status_code] += 1
        OPERATIONS[f"{method} {path}"] += 1
        assert response.status_code < 500, (
            f"{method} {path} -> {response.status_code}: {response.text[:500]}\n"
            f"{case.as_curl_command()}"
        )
        if 400 <= response.status_code < 500:
            body = response.json()
            assert isinstance(body.get("detail"), str) and body["detail"], response.text[:500]

    fuzz()
    assert sent, "no request was generated"


@pytest.fixture(scope="module")
def clip_schema():
    """The same server over a fast in-memory run *with* a visual head (a hashing encoder
    stands in for CLIP), so /localize decodes the fuzzed uploads and visual modes answer."""
    from test_server import fast_memory

    app = create_app(prepare_memory(fast_memory(visual=True), warm=False), run_name="clip")
    return schemathesis.openapi.from_asgi("/openapi.json", app)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["positive", "negative"])
@pytest.mark.parametrize(
    "method, path", [("POST", "/localize"), ("POST", "/query"), ("POST", "/viewer/scores")]
)
def test_no_5xx_with_a_visual_head(clip_schema, method, path, mode):
    _fuzz(clip_schema, method, path, mode)
