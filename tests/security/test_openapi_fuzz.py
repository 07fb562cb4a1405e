"""The served OpenAPI document, fuzzed: no input makes the server answer 5xx, and every answer
conforms to the document (status codes, content types, response schemas).

Schemathesis generates requests for every operation from the document the server itself
publishes (``/openapi.json``), valid and invalid alike, and sends them over real HTTP to a
real uvicorn on loopback with a real token. Seeded (``derandomize``), bounded in examples so
that CI stays short; the test asserts that at least ``MIN_REQUESTS`` requests
were made and that none got a server error.
"""

from __future__ import annotations

import itertools
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode, checks

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "service"))
from _service_testkit import LiveServer, live_server

pytestmark = pytest.mark.slow

MIN_REQUESTS = 1000
EXAMPLES_PER_OPERATION = 60
CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_schema_conformance,
]


def _served_schema() -> dict:
    """The document as served (fetched once, from a throw-away app: same code, same routes)."""
    from service.app import create_app
    from service.settings import Settings

    return create_app(Settings(storage_dir=Path("/nonexistent-icgd-storage"))).openapi()


@schemathesis.serializer("application/offset+octet-stream")
def _tus_chunk(ctx, value) -> bytes:
    """A tus PATCH body is raw bytes (generated as a binary string)."""
    if isinstance(value, bytes):
        return value
    return str(value).encode()


schema = schemathesis.openapi.from_dict(_served_schema())


@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[tuple[LiveServer, str]]:
    tokens = {"fuzzer": ""}
    with live_server(tmp_path_factory.mktemp("fuzz") / "storage", tokens=tokens) as live:
        served = httpx.get(f"{live.url}/openapi.json").json()
        assert served == schema.raw_schema, "the fuzzed document is not the one served"
        yield live, tokens["fuzzer"]
        assert httpx.get(f"{live.url}/healthz").status_code == 200


def test_no_server_errors_and_answers_conform_on_every_operation(server):
    """Every operation of the document, fuzzed in one test (so the tally below is this test's
    own, whatever process or order the suite runs it in)."""
    live, token = server
    tally = {"requests": 0, "server_errors": 0, "operations": set()}
    operations = [result.ok() for result in schema.get_all_operations()]
    # Valid requests for each operation, then invalid ones with a budget of their own, as
    # schemathesis's own runner does.
    for operation, mode in itertools.product(operations, GenerationMode):

        @given(case=operation.as_strategy(mode))
        @settings(
            max_examples=EXAMPLES_PER_OPERATION,
            derandomize=True,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            database=None,
        )
        def fuzz(case):
            tally["operations"].add(f"{case.operation.method.upper()} {case.operation.path}")
            tally["requests"] += 1
            response = case.call(base_url=live.url, headers={"Authorization": f"Bearer {token}"})
            if response.status_code >= 500:
                tally["server_errors"] += 1
            case.validate_response(response, checks=CHECKS)

        try:
            fuzz()
        except Unsatisfiable:
            if mode is GenerationMode.POSITIVE:
                raise
            # the operation has nothing a request could get wrong (no parameters, no body)
    expected = {
        f"{method.upper()} {path}"
        for path, item in schema.raw_schema["paths"].items()
        for method in item
        if method in {"get", "put", "post", "delete", "patch", "head", "options"}
    }
    print(
        f"fuzzed {tally['requests']} requests over {len(tally['operations'])} operations, "
        f"{tally['server_errors']} server errors"
    )
    assert tally["operations"] == expected
    assert tally["requests"] >= MIN_REQUESTS
    assert tally["server_errors"] == 0
