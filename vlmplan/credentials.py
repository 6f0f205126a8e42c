"""Credentials (API keys): read from the environment, or from a ``.env`` file the user names
with ``env_file=``, and never written anywhere.

Keys never enter the config, so the resolved config, MLflow params and Hydra's files cannot hold
them. What could still carry one is text that comes back from outside: an error message that
echoes a request, a log line of a library, a hostile server's response. :func:`redact` removes
every credential-like environment value from such text; the model client applies it to errors
and responses, and :func:`install_log_redaction` to every log record.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

REDACTED = "[redacted]"
# Environment variables whose values are credentials (by name), and a floor on what counts.
_SECRET_NAME = re.compile(r"(API_?KEY|TOKEN|SECRET|PASSWORD|CREDENTIAL)", re.IGNORECASE)
_MIN_SECRET_CHARS = 8


class EnvFileError(ValueError):
    """A ``.env`` file that cannot be read, with the line at fault (never its value)."""


def load_env_file(path: str | Path) -> list[str]:
    """Set the ``KEY=VALUE`` lines of a ``.env`` file in the environment, where not set already
    (the environment wins). Returns the names set. Values are never logged."""
    path = Path(path).expanduser()
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as err:
        raise EnvFileError(f"env_file={path}: cannot read it ({err.strerror})") from None
    loaded = []
    for number, line in enumerate(lines, start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("export "):
            line = line[len("export ") :].lstrip()
        name, sep, value = line.partition("=")
        name = name.strip()
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            raise EnvFileError(f"env_file={path}, line {number}: expected NAME=value")
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        if name not in os.environ:
            os.environ[name] = value
            loaded.append(name)
    return loaded


def secret_values() -> list[str]:
    """The values of credential-like environment variables, longest first."""
    values = {
        value
        for name, value in os.environ.items()
        if _SECRET_NAME.search(name) and len(value) >= _MIN_SECRET_CHARS
    }
    return sorted(values, key=len, reverse=True)


def redact(text: str) -> str:
    for value in secret_values():
        if value in text:
            text = text.replace(value, REDACTED)
    return text


class RedactingFilter(logging.Filter):
    """Rewrites a record's message with every secret removed (attach it to handlers: a logger's
    own filters do not see records that propagate from its children)."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        clean = redact(message)
        if clean != message:
            record.msg, record.args = clean, None
        if record.exc_info and record.exc_info[1] is not None:
            trace = logging.Formatter().formatException(record.exc_info)
            clean = redact(trace)
            if clean != trace:
                record.exc_text, record.exc_info = clean, None
        return True


def install_log_redaction() -> None:
    """Redact on every handler of the root logger (Hydra's console and file handlers)."""
    for handler in logging.getLogger().handlers:
        if not any(isinstance(f, RedactingFilter) for f in handler.filters):
            handler.addFilter(RedactingFilter())
