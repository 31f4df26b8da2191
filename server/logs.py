"""Log hygiene: no secret in a log line, and a start that says only what a user needs.

A token that still arrives in a URL (`?token=` from an old link, or a
`rolah_token=` cookie echoed somewhere) would otherwise be written by
uvicorn's access log (`GET /jobs/2/live/?token=... 303`). `install_redaction`
puts one `RedactSecrets` filter on uvicorn's loggers, the service's and on
the handlers they write through; it rewrites the message, its arguments and
the traceback text before any handler formats them. `quiet` lowers loggers
for the length of a call (alembic's INFO lines at start).
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections.abc import Iterable, Iterator
from typing import Any

REDACTED = "[redacted]"
TOKEN_PARAM = re.compile(r"((?:^|[?&;\s\"'])[\w.-]*token=)[^&;\s\"'#]+", re.IGNORECASE)
"""`token=VALUE` after the start of a query, `&`, `;` (cookies), a space or a quote."""
LOGGERS = (
    "uvicorn",
    "uvicorn.error",
    "uvicorn.access",
    "uvicorn.asgi",
    "rolah",
    "rolah.server",
    "rolah.serve",
    "fastapi",
    "httpx",
    "websockets",
)
"""Loggers that see requests; a filter on a logger only sees the records logged on it."""


class RedactSecrets(logging.Filter):
    """Replaces `token=VALUE` and every known secret with `[redacted]` in a record."""

    def __init__(self, secrets: Iterable[str] = ()) -> None:
        super().__init__()
        self.secrets: set[str] = set()
        self.add(*secrets)

    def add(self, *secrets: str | None) -> None:
        self.secrets.update(s for s in secrets if s and len(s) >= 8)

    def redact(self, text: str) -> str:
        text = TOKEN_PARAM.sub(rf"\1{REDACTED}", text)
        for secret in self.secrets:
            text = text.replace(secret, REDACTED)
        return text

    def _arg(self, value: Any) -> Any:
        if isinstance(value, str):
            return self.redact(value)
        if isinstance(value, int | float | bool) or value is None:
            return value  # keeps %d and %f working
        shown = str(value)
        clean = self.redact(shown)
        return value if clean == shown else clean

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(self._arg(a) for a in record.args)
        elif isinstance(record.args, dict):
            record.args = {k: self._arg(v) for k, v in record.args.items()}
        try:
            whole = record.getMessage()
        except (TypeError, ValueError):  # a malformed call: logging reports it itself
            whole = None
        if whole is not None and self.redact(whole) != whole:
            # the secret is in the template or spans it and an argument ("token=%s"):
            # keep the finished line. uvicorn's access lines never come here, their
            # template being fixed, so its formatter still finds its arguments.
            record.msg, record.args = self.redact(whole), None
        if record.exc_info and not record.exc_text:
            record.exc_text = logging.Formatter().formatException(record.exc_info)
        if record.exc_text:
            record.exc_text = self.redact(record.exc_text)
        return True


REDACT = RedactSecrets()
"""The process's one filter: installing it twice adds nothing."""


def install_redaction(*secrets: str | None) -> RedactSecrets:
    """Put REDACT (knowing `secrets` too) on LOGGERS and on the handlers they and root use.

    Call it after whatever configures the handlers (uvicorn.Config replaces its own):
    `rolah serve` does, and create_app does for an app run any other way.
    """
    REDACT.add(*secrets)
    loggers = [logging.getLogger(name) for name in LOGGERS] + [logging.getLogger()]
    for logger in loggers:
        if REDACT not in logger.filters:
            logger.addFilter(REDACT)
        for handler in logger.handlers:
            if REDACT not in handler.filters:
                handler.addFilter(REDACT)
    return REDACT


@contextlib.contextmanager
def quiet(*names: str, level: int = logging.WARNING) -> Iterator[None]:
    """Loggers `names` at `level` at least while the block runs, then as they were."""
    loggers = [logging.getLogger(name) for name in names]
    before = [logger.level for logger in loggers]
    for logger in loggers:
        if logger.getEffectiveLevel() < level:
            logger.setLevel(level)
    try:
        yield
    finally:
        for logger, old in zip(loggers, before, strict=True):
            logger.setLevel(old)
