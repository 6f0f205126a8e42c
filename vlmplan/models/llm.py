"""Language models through litellm: hosted providers, or any OpenAI-compatible server.

litellm is imported on first use (about 3 s), with its bundled price table (it would fetch one
from the internet otherwise). Retries with exponential back-off on rate limits, timeouts,
connection and server errors; when they run out the trial becomes invalid, with the reason.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any

from vlmplan.credentials import redact
from vlmplan.models.base import ModelConfigError, ModelServiceError, Query, Reply
from vlmplan.models.cache import ResponseCache, request_key

log = logging.getLogger(__name__)
_import_lock = threading.Lock()
BACKOFF_BASE_S = 1.0
BACKOFF_MAX_S = 30.0


def import_litellm():
    with _import_lock:
        os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
        os.environ.setdefault("LITELLM_LOG", "ERROR")
        import litellm

        litellm.suppress_debug_info = True
        litellm.telemetry = False
        return litellm


class LiteLLMModel:
    """One litellm model string (``provider/model``), optionally at ``api_base``."""

    def __init__(self, options: dict[str, Any], cache_dir: str | None = None) -> None:
        self.id = options["id"]
        self.name = options.get("name")
        if not self.name:
            raise ModelConfigError(f"model={self.id} needs model.name=<litellm model string>")
        self.api_base = options.get("api_base")
        self.api_key_env = options.get("api_key_env")
        self.timeout = float(options.get("timeout", 120.0))
        self.num_retries = int(options.get("num_retries", 4))
        self.temperature = float(options.get("temperature", 0.0))
        self.max_tokens = int(options.get("max_tokens", 4096))
        self.takes_images = bool(options.get("images", True))
        self.cache = ResponseCache(cache_dir) if cache_dir and self.temperature == 0.0 else None
        self.backoff_base_s = float(options.get("backoff_base_s", BACKOFF_BASE_S))

    def check_ready(self) -> None:
        if self.api_key_env and not os.environ.get(self.api_key_env) and not self.api_base:
            raise ModelConfigError(
                f"model={self.id} needs an API key: set the environment variable {self.api_key_env} "
                f"(or point model.api_base at a server that needs none)"
            )

    def describe(self) -> dict[str, str]:
        return {"model_string": str(self.name), "endpoint": self.api_base or "provider default"}

    def _request(self, query: Query) -> dict[str, Any]:
        return {
            "model": self.name,
            "messages": query.messages,
            "temperature": self.temperature,
            "max_tokens": self.max_tokens,
        }

    def complete(self, query: Query) -> Reply:
        request = self._request(query)
        key = (
            request_key(str(self.name), self.api_base, request) if self.cache is not None else None
        )
        if self.cache is not None and key is not None:
            hit = self.cache.get(key)
            if hit is not None:
                return Reply(
                    hit["text"],
                    hit.get("prompt_tokens", 0),
                    hit.get("completion_tokens", 0),
                    0.0,
                    True,
                    0.0,
                    {"cached_cost_usd": hit.get("cost_usd", 0.0)},
                )
        reply = self._call(request)
        if self.cache is not None and key is not None:
            self.cache.put(
                key,
                str(self.name),
                {
                    "text": reply.text,
                    "prompt_tokens": reply.prompt_tokens,
                    "completion_tokens": reply.completion_tokens,
                    "cost_usd": reply.cost_usd,
                },
            )
        return reply

    def _call(self, request: dict[str, Any]) -> Reply:
        litellm = import_litellm()
        retryable: tuple[type[BaseException], ...] = (
            *_retryable_errors(litellm),
            MalformedResponse,
        )
        kwargs: dict[str, Any] = dict(request, timeout=self.timeout, num_retries=0)
        if self.api_base:
            kwargs["api_base"] = self.api_base
        if self.api_key_env and os.environ.get(self.api_key_env):
            kwargs["api_key"] = os.environ[self.api_key_env]
        elif self.api_base:
            kwargs.setdefault("api_key", "none")  # a local server that checks no key
        last: BaseException | None = None
        start = time.perf_counter()
        for attempt in range(self.num_retries + 1):
            try:
                response = litellm.completion(**kwargs)
                text = redact(_content(response))  # a key echoed by a server is never stored
                usage = getattr(response, "usage", None)
                try:
                    cost = float(litellm.completion_cost(completion_response=response) or 0.0)
                except Exception:
                    cost = 0.0
                return Reply(
                    text,
                    int(getattr(usage, "prompt_tokens", 0) or 0),
                    int(getattr(usage, "completion_tokens", 0) or 0),
                    cost,
                    False,
                    time.perf_counter() - start,
                )
            except retryable as err:
                last = err
                if attempt < self.num_retries:
                    delay = min(BACKOFF_MAX_S, self.backoff_base_s * 2**attempt)
                    log.warning(
                        "%s: %s; retry %d/%d in %.1f s",
                        self.id,
                        _describe(err),
                        attempt + 1,
                        self.num_retries,
                        delay,
                    )
                    time.sleep(delay)
            except Exception as err:  # not worth retrying: authentication, a bad request, ...
                raise ModelServiceError(f"{self.id}: {_describe(err)}") from err
        assert last is not None
        raise ModelServiceError(
            f"{self.id}: gave up after {self.num_retries + 1} attempts: {_describe(last)}"
        ) from last


class MalformedResponse(Exception):
    """A completion without the parts every completion has (the service's fault, retried)."""


def _content(response: Any) -> str:
    """The message text; empty for a null content (a refusal: the model's own answer)."""
    try:
        choices = response.choices
        message = choices[0].message
    except (AttributeError, IndexError, TypeError):
        raise MalformedResponse("malformed response: no choices[0].message") from None
    text = getattr(message, "content", None)
    return text if isinstance(text, str) else ("" if text is None else str(text))


def _retryable_errors(litellm) -> tuple[type[BaseException], ...]:
    names = (
        "RateLimitError",
        "Timeout",
        "APIConnectionError",
        "InternalServerError",
        "ServiceUnavailableError",
        "APIError",
        "BadGatewayError",
    )
    return tuple(getattr(litellm, n) for n in names if isinstance(getattr(litellm, n, None), type))


def _describe(err: BaseException) -> str:
    text = redact(str(err)).replace("\n", " ")
    if len(text) > 300:
        text = text[:300] + "..."
    return f"{type(err).__name__}: {text}"
