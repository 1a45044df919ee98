"""Fixtures of the real-backend tests: an emulated daisy chain of three C-863 on a pty."""

from __future__ import annotations

import pytest

from real_helpers import emulated_chain


@pytest.fixture
def chain():
    server = emulated_chain()
    try:
        yield server
    finally:
        server.close()
