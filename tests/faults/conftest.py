"""Fault scenarios need root (a tmpfs for the host's disk) and libfaketime (a clock jump): skip with
the reason where the machine cannot stage them."""

from __future__ import annotations

import pytest

from tests.faults.harness import FaultSetupError, Scenario


@pytest.fixture
def scenario(tmp_path):
    made: list[Scenario] = []

    def make(pair: tuple[str, str], point: int = 2, **kw) -> Scenario:
        s = Scenario(tmp_path, pair, point, **kw)
        made.append(s)
        try:
            s.setup()
        except FaultSetupError as exc:
            s.teardown()
            pytest.skip(str(exc))
        return s

    yield make
    for s in made:
        s.teardown()
