"""The server's query and goto answers carry the memory's objects and ``found`` (fields added
to the response, nothing taken away)."""

from __future__ import annotations

import numpy as np
from fastapi.testclient import TestClient

from clipfields.server import create_app
from test_server import fast_memory


def test_query_response_has_objects_and_found():
    mem = fast_memory()
    client = TestClient(create_app(mem, run_name="room"))
    r = client.post("/query", json={"text": "chair", "top_k": 3})
    assert r.status_code == 200, r.text
    body = r.json()
    assert {"query", "mode", "best", "score", "top_k"} <= set(body)
    assert body["found"] is True and body["objects"][0]["label"] == "chair"
    o = body["objects"][0]
    assert set(o["box"]) == {"min", "max"} and len(o["centroid"]) == 3 and o["point_count"] > 0
    assert o["best_point"]["xyz"] == body["best"]  # the best point is inside the best object
    want = mem.query("chair", top_k=3)
    np.testing.assert_allclose(body["best"], want.best, atol=1e-9)
    absent = client.post("/query", json={"text": "a red bicycle"}).json()
    assert absent["found"] is False
    assert absent["found_rule"]["reference_score"] > absent["found_rule"]["score"]
    # the OpenAPI schema documents the new fields
    props = client.get("/openapi.json").json()["components"]["schemas"]["QueryResponse"]
    assert {"found", "found_rule", "objects"} <= set(props["properties"])


def test_goto_looks_at_the_object_and_refuses_absent_things():
    mem = fast_memory()
    client = TestClient(create_app(mem, run_name="room"))
    goal = client.post("/goto", json={"text": "table"}).json()
    obj = mem.query("table").object
    np.testing.assert_allclose(goal["target"], obj.centroid, atol=1e-9)
    assert goal["object"]["label"] == "table" and goal["found"] is True
    r = client.post("/goto", json={"text": "a red bicycle"})
    assert r.status_code == 422 and "not in this scene" in r.json()["detail"]
