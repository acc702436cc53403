"""The off-screen GL backend the rendering tests need: without one they skip, unless
``STARSHIP_MJ_REQUIRE_GL=1`` (as in CI: .ci/run), where its absence fails them loudly."""

from __future__ import annotations

import os

import pytest

from starship_mj import gl_backend
from starship_mj.errors import RenderBackendError

REQUIRE_GL_ENV = "STARSHIP_MJ_REQUIRE_GL"


def _no_backend(exc: RenderBackendError) -> None:
    """Fail where a backend is required, else return (the caller skips or renders nothing)."""
    if os.environ.get(REQUIRE_GL_ENV) == "1":
        pytest.fail(f"{REQUIRE_GL_ENV}=1 but no off-screen GL backend: {exc}")


def gl_backend_or_skip() -> str:
    """The working GL backend's name; skip the test without one (fail if one is required)."""
    try:
        return gl_backend.select_backend()
    except RenderBackendError as exc:
        _no_backend(exc)
        pytest.skip(f"no off-screen GL backend: {exc}")


def gl_available() -> bool:
    """Whether a GL backend works (a test then renders, else runs without video); fails the test
    if one is required and none works."""
    try:
        gl_backend.select_backend()
    except RenderBackendError as exc:
        _no_backend(exc)
        return False
    return True
