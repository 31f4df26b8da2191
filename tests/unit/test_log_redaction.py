"""server/logs.py: a token in a log line is redacted, whatever logger, argument or traceback."""

from __future__ import annotations

import io
import logging
from collections.abc import Iterator

import pytest

from server.logs import REDACTED, RedactSecrets, install_redaction, quiet

SECRET = "s3cret-token-value-0123456789"


@pytest.fixture
def captured() -> Iterator[io.StringIO]:
    """A handler on uvicorn.access, as uvicorn's own is, with the filter installed after it."""
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    logger = logging.getLogger("uvicorn.access")
    logger.addHandler(handler)
    old = logger.level
    logger.setLevel(logging.INFO)
    install_redaction(SECRET)
    try:
        yield out
    finally:
        logger.removeHandler(handler)
        logger.setLevel(old)


def test_uvicorns_access_line_loses_the_query_token(captured: io.StringIO) -> None:
    access = logging.getLogger("uvicorn.access")
    access.info(
        '%s - "%s %s HTTP/%s" %d', "127.0.0.1:5", "GET", "/jobs/2/live/?token=abc", "1.1", 303
    )
    access.info("cookie rolah_token=%s; other=1", "whatever-it-is")
    text = captured.getvalue()
    assert f'/jobs/2/live/?token={REDACTED} HTTP/1.1" 303' in text
    assert "abc" not in text and "whatever-it-is" not in text


def test_the_known_token_is_redacted_anywhere(captured: io.StringIO) -> None:
    access = logging.getLogger("uvicorn.access")
    access.info("header Bearer %s", SECRET)
    access.info({"token": SECRET}.__repr__())
    try:
        raise ValueError(f"bad {SECRET}")
    except ValueError:
        access.exception("failed")
    text = captured.getvalue()
    assert SECRET not in text and text.count(REDACTED) == 3 and "ValueError" in text


def test_a_child_logger_is_redacted_through_the_root_handler() -> None:
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        install_redaction()
        logging.getLogger("rolah.some.module").warning("GET /x?a=1&token=%s", "zzz-yyy")
    finally:
        root.removeHandler(handler)
    assert out.getvalue().strip() == f"GET /x?a=1&token={REDACTED}"


def test_numbers_and_other_words_are_left_alone() -> None:
    f = RedactSecrets()
    assert (
        f.redact("tokens=3 lease_s=30 /api/v1/jobs?after=5")
        == "tokens=3 lease_s=30 /api/v1/jobs?after=5"
    )
    record = logging.LogRecord("x", logging.INFO, __file__, 1, "%d %.1f", (3, 2.5), None)
    f.filter(record)
    assert record.getMessage() == "3 2.5"


def test_quiet_lowers_a_logger_for_the_block_only() -> None:
    logger = logging.getLogger("alembic.runtime.migration")
    logger.setLevel(logging.INFO)
    with quiet("alembic.runtime.migration"):
        assert not logger.isEnabledFor(logging.INFO)
    assert logger.isEnabledFor(logging.INFO)
    logger.setLevel(logging.NOTSET)
