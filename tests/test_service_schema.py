"""schemathesis over the OpenAPI schema of a real `scots serve` (no dispatcher): every operation, requests
the schema allows and requests it does not, each sent with and without the token. No answer is a server error
(5xx), and every answer matches the schema (status code documented, content type, body). Bounded: a few
examples per operation and mode."""

from __future__ import annotations

import time

import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from service_helpers import AUTH, TOKEN

from service.local.server import local_server

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis not installed (the dev extra)")
from schemathesis import GenerationMode, checks  # noqa: E402

MAX_EXAMPLES = 15  # per operation and mode; each example is sent twice (with and without the token)
BUDGET_S = 120.0
CHECKS = [
    checks.not_a_server_error,
    checks.status_code_conformance,
    checks.content_type_conformance,
    checks.response_schema_conformance,
]


def _fuzz(op, mode, label: str, url: str, sent: dict[str, int]) -> None:
    @settings(
        max_examples=MAX_EXAMPLES,
        deadline=None,
        database=None,
        derandomize=True,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    @given(case=op.as_strategy(generation_mode=mode))
    def run(case) -> None:
        for headers in (AUTH, {}):
            response = case.call(base_url=url, headers=headers, timeout=30)
            sent[label] = sent.get(label, 0) + 1
            case.validate_response(response, checks=CHECKS, headers=headers)  # raises naming the check and case

    try:
        run()
    except Unsatisfiable:  # an operation without parameters has no invalid request
        assert mode == GenerationMode.NEGATIVE, label


def test_every_operation_answers_within_its_schema_with_and_without_the_token(tmp_path):
    with local_server(tmp_path / "data", TOKEN, extra_env={"SCOTS_START_DISPATCHER": "false"}) as server:
        schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
        operations = [result.ok() for result in schema.get_all_operations()]
        assert len(operations) >= 13
        sent: dict[str, int] = {}
        started = time.monotonic()
        for op in operations:
            label = f"{op.method.upper()} {op.path}"
            for mode in GenerationMode:  # requests the schema allows, and requests it does not
                _fuzz(op, mode, label, server.url, sent)
            assert time.monotonic() - started < BUDGET_S, f"over {BUDGET_S} s after {label}"
        total = sum(sent.values())
        print(f"schemathesis: {total} requests over {len(sent)} operations: {sent}")
        assert len(sent) == len(operations) and total >= 2 * len(operations)
