"""What a litellm reply and a litellm error mean: the text, the finish reason and the token
counts a reply carries (absurd values refused), a server's Retry-After, and which errors a
retry can fix, which the configuration must, and which belong to one query."""

from __future__ import annotations

import datetime
import email.utils
import math
from types import ModuleType
from typing import Any

from vlmplan.credentials import redact

MAX_TOKENS = 10_000_000  # more tokens in one request is not a count, it is a fault


def usage_of(usage: Any) -> tuple[tuple[int, int], list[str]]:
    """(prompt, completion) tokens as the server reports them; a count that is not a whole
    number from 0 to MAX_TOKENS is recorded as 0 (unknown), with a note."""
    counts, notes = [], []
    for field in ("prompt_tokens", "completion_tokens"):
        value = getattr(usage, field, None)
        if value is None:
            counts.append(0)
            continue
        try:
            number = float(value)
        except (TypeError, ValueError):
            number = math.nan
        if not (math.isfinite(number) and number == int(number) and 0 <= number <= MAX_TOKENS):
            notes.append(f"{field} {value!r} refused as absurd (recorded as 0, unknown)")
            counts.append(0)
        else:
            counts.append(int(number))
    return (counts[0], counts[1]), notes


def retry_after(err: BaseException) -> float | None:
    """Seconds from a ``Retry-After`` header (delta-seconds or an HTTP date), if any."""
    headers = getattr(err, "litellm_response_headers", None) or getattr(
        getattr(err, "response", None), "headers", None
    )
    if not headers:
        return None
    value = headers.get("retry-after") or headers.get("Retry-After")
    if value is None:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(str(value))
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=datetime.timezone.utc)
    return max(0.0, (when - datetime.datetime.now(datetime.timezone.utc)).total_seconds())


class MalformedResponse(Exception):
    """A completion without the parts every completion has (the service's fault, retried)."""


class EmptyCompletion(Exception):
    """A 200 reply with no content, no tool call and no completion token: the server failed
    (self-hosted servers do this under memory pressure), so it is retried like a 5xx."""


# The variable each provider's key is read from when the preset names none.
PROVIDER_KEYS = {
    "openai": "OPENAI_API_KEY",
    "gemini": "GEMINI_API_KEY",
    "anthropic": "ANTHROPIC_API_KEY",
    "deepinfra": "DEEPINFRA_API_KEY",
}


def content_of(response: Any) -> tuple[str, str | None]:
    """The message text and the finish reason. A plan sent only as a tool call is read from the
    call's arguments; a null content with no tool call is empty text."""
    try:
        choice = response.choices[0]
        message = choice.message
    except (AttributeError, IndexError, TypeError):
        raise MalformedResponse("malformed response: no choices[0].message") from None
    reason = getattr(choice, "finish_reason", None)
    reason = str(reason) if reason is not None else None
    text = getattr(message, "content", None)
    text = text if isinstance(text, str) else ("" if text is None else str(text))
    if not text.strip():
        calls = getattr(message, "tool_calls", None) or []
        arguments = [getattr(getattr(c, "function", None), "arguments", None) for c in calls]
        text = "\n".join(a for a in arguments if isinstance(a, str))
    return text, reason


def fatal_errors(litellm: ModuleType) -> tuple[type[BaseException], ...]:
    """What no retry fixes: 400 (a request the service rejects), 401, 403, 404, 422."""
    names = (
        "AuthenticationError",
        "PermissionDeniedError",
        "NotFoundError",
        "BadRequestError",
        "UnprocessableEntityError",
    )
    return error_types(litellm, names)


def not_fatal_errors(litellm: ModuleType) -> tuple[type[BaseException], ...]:
    """Bad requests that belong to one query, not to the configuration: the trial is invalid."""
    return error_types(litellm, ("ContextWindowExceededError", "ContentPolicyViolationError"))


def error_types(litellm: ModuleType, names: tuple[str, ...]) -> tuple[type[BaseException], ...]:
    """The exception classes of these names that this litellm version has."""
    return tuple(getattr(litellm, n) for n in names if isinstance(getattr(litellm, n, None), type))


def retryable_errors(litellm: ModuleType) -> tuple[type[BaseException], ...]:
    names = (
        "RateLimitError",
        "Timeout",
        "APIConnectionError",
        "InternalServerError",
        "ServiceUnavailableError",
        "APIError",
        "BadGatewayError",
    )
    return error_types(litellm, names)


def describe_error(err: BaseException) -> str:
    text = redact(str(err)).replace("\n", " ")
    if len(text) > 300:
        text = text[:300] + "..."
    return f"{type(err).__name__}: {text}"
