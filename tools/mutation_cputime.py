"""pytest plugin of the mutation runner's coverage run (tools/mutation.py): each test's CPU time.

    pytest -p tools.mutation_cputime ...   (writes {node id: seconds} to $REACHSTEER_MUTATION_CPUTIME)

The runner gives each mutant the fastest covering tests that fit its budget. Timed on the wall
clock, that choice shrank whenever other work loaded the shared cores, and the kill rate moved
with the load (survivors whose killing test no longer fit). A process's CPU time does not grow
with the load on the other cores, so the choice, and the score, stays that of the code.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from typing import Any

import pytest

_SECONDS: dict[str, float] = {}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    start = time.process_time()  # setup, call and teardown, as the mutant's run pays them
    yield
    _SECONDS[item.nodeid] = time.process_time() - start


def pytest_sessionfinish(session: pytest.Session, exitstatus: Any) -> None:
    path = os.environ.get("REACHSTEER_MUTATION_CPUTIME")
    if path:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(_SECONDS, f)
