"""Fuzz every operation of the API from its own OpenAPI schema (schemathesis): never a server error.

Both schema-conforming (positive) and schema-violating (negative) requests are generated, with the
token, against the real server; the time spent is bounded (a budget shared by all operations).
"""

from __future__ import annotations

import time

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

BUDGET_S = 45.0
EXAMPLES = 30
STREAMS = ("/api/events", "/api/cameras/{camera}/preview.mjpg")  # endless by design; tested in test_api


def test_fuzz_api_has_no_server_errors(web, idle):
    headers = {"Authorization": f"Bearer {web.token}"}
    raw = httpx.get(web.url + "/api/openapi.json", headers=headers).json()
    schema = schemathesis.openapi.from_dict(raw)
    saved_settings = idle.devices["cam0"].settings()
    failures: list[str] = []
    counts = {"requests": 0, "operations": 0}
    deadline = time.monotonic() + BUDGET_S
    try:
        for result in schema.get_all_operations():
            op = result.ok()
            if op.path in STREAMS:
                continue
            counts["operations"] += 1
            for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
                if time.monotonic() > deadline:
                    break

                @given(case=op.as_strategy(generation_mode=mode))
                @settings(
                    max_examples=EXAMPLES,
                    deadline=None,
                    database=None,
                    derandomize=True,
                    phases=[Phase.explicit, Phase.generate],
                    suppress_health_check=list(HealthCheck),
                )
                def exercise(case):
                    if time.monotonic() > deadline:
                        return
                    response = case.call(base_url=web.url, headers=headers, timeout=20)
                    counts["requests"] += 1
                    if response.status_code >= 500:
                        failures.append(
                            f"{case.method} {case.formatted_path} {case.body!r} {case.query!r} -> "
                            f"{response.status_code} {response.text[:200]}"
                        )

                try:
                    exercise()
                except Unsatisfiable:  # nothing to violate (no parameters, no body): positive only
                    assert mode is GenerationMode.NEGATIVE, op.label
                if idle.engine.busy():  # a generated start command found a real plan: let it end
                    idle.engine.abort("fuzz")
                    idle.engine.wait(10)
    finally:
        if idle.engine.busy():
            idle.engine.abort("fuzz")
            idle.engine.wait(10)
        idle.devices["cam0"].configure(saved_settings)
    assert not failures, "\n".join(failures[:20])
    assert counts["operations"] >= 15 and counts["requests"] > 200, counts
    print(f"fuzzed {counts['operations']} operations with {counts['requests']} requests")


@pytest.fixture(autouse=True)
def _quiet_rate_limits(web):
    """Generated requests come fast; 429s are fine but would hide what lies behind them."""
    from agent.web.auth import RateLimiter

    saved = web.motion_limit, web.trigger_limit
    web.motion_limit = web.trigger_limit = RateLimiter(60_000, burst=1000)
    yield
    web.motion_limit, web.trigger_limit = saved
