"""Language models through litellm: hosted providers, or any OpenAI-compatible server.

litellm (4 to 8 s to import) is imported by the job's own thread in :meth:`LiteLLMModel.warm_up`,
before the job waits for its store, with its bundled price table (it would fetch one from the
internet otherwise). Retries with exponential back-off on rate limits, timeouts,
connection and server errors, and on an empty completion (no text, no tool call, no completion
token: the server failed); when they run out the trial becomes invalid, with the reason. A
failure no retry can fix (a refused key, an unknown model, a rejected request) raises
:class:`ModelFatalError`, which stops the job.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from types import ModuleType
from typing import Any

from vlmplan.credentials import redact, register_secret
from vlmplan.models.base import (
    ModelBase,
    ModelConfigError,
    ModelFatalError,
    ModelServiceError,
    Query,
    Reply,
)
from vlmplan.models.cache import request_key
from vlmplan.models.replies import (
    PROVIDER_KEYS,
    EmptyCompletion,
    MalformedResponse,
    content_of,
    describe_error,
    fatal_errors,
    not_fatal_errors,
    retry_after,
    retryable_errors,
    usage_of,
)
from vlmplan.models.requests import RequestDeadline, completion_within, request_slots
from vlmplan.retry import Stopped, retry

log = logging.getLogger(__name__)
_import_lock = threading.Lock()  # held only while litellm is imported, never around a wait
BACKOFF_MAX_S = 30.0
MAX_COST_USD = 100.0  # likewise for the price of one request


def import_litellm() -> ModuleType:
    """litellm, imported once (later calls wait for an import under way, as the background
    one of :meth:`LiteLLMModel.warm_up`, and then return at once)."""
    with _import_lock:
        os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
        os.environ.setdefault("LITELLM_LOG", "ERROR")
        # litellm copies every request's messages for its logging record with each base64
        # image cut short, a scan of every string, under the interpreter lock, for a record no
        # callback of ours reads (0: the record refers to the messages as they are)
        os.environ.setdefault("MAX_BASE64_LENGTH_FOR_LOGGING", "0")
        import litellm

        litellm.suppress_debug_info = True
        litellm.telemetry = False
        return litellm


def _import_quietly() -> None:
    try:
        import_litellm()
    except Exception as err:  # the first request imports again, and reports it
        log.debug("importing litellm ahead of the first request failed: %s: %s",
                  type(err).__name__, err)  # fmt: skip


class LiteLLMModel(ModelBase):
    """One litellm model string (``provider/model``), optionally at ``api_base``."""

    def __init__(
        self,
        *,
        name: str | None,
        api_base: str | None,
        api_key_env: str | None,
        backoff_base_s: float,
        retry_budget_s: float,
        retry_after_max_s: float,
        price_per_mtok: list[float] | None,
        temperature: float,
        max_tokens: int,
        thinking_budget: int | None,
        images: bool,
        max_concurrency: int,
        **common: Any,
    ) -> None:
        """The fields of :class:`~vlmplan.models.configs.LiteLLMConfig`, which holds their
        defaults (``timeout`` and ``num_retries`` are among the common ones)."""
        super().__init__(**common)
        self.name = name
        if not self.name:
            raise ModelConfigError(f"model={self.id} needs model.name=<litellm model string>")
        self.api_base = api_base
        self.api_key_env = api_key_env
        if self.api_key_env:  # its value is a key whatever the variable's name: never written
            register_secret(os.environ.get(self.api_key_env))
        self.temperature = float(temperature)
        self.max_tokens = int(max_tokens)
        self.thinking_budget = int(thinking_budget) if thinking_budget is not None else None
        self.takes_images = bool(images)
        self.max_concurrency = int(max_concurrency)  # read by trial_workers=auto, from the config
        self.backoff_base_s = float(backoff_base_s)
        self.retry_budget_s = float(retry_budget_s)
        self.retry_after_max_s = float(retry_after_max_s)
        self.price_per_mtok: tuple[float, float] | None = (
            (float(price_per_mtok[0]), float(price_per_mtok[1])) if price_per_mtok else None
        )

    def check_ready(self) -> None:
        if self.api_key_env and not os.environ.get(self.api_key_env) and not self.api_base:
            raise ModelConfigError(
                f"model={self.id} needs an API key: set the environment variable {self.api_key_env} "
                f"(or point model.api_base at a server that needs none)"
            )

    def warm_up(self) -> None:
        """Import litellm now (a second call waits for the first's import, then returns). The
        command calls it on a thread of its own while the job makes its renderer and scene
        (``vlmplan.run.warm_up_behind``), where mlflow is imported in another process; else
        on the job's thread before its store is opened: two imports at once on two threads
        hand the interpreter lock back and forth at every file read (the first request came
        2 s later that way, 13.6 s against 11.4 s, ``bench/startup.py``). A failed import is
        not reported here: the first request imports again and fails as it would have, with
        the error in the trial's record."""
        _import_quietly()

    def describe(self) -> dict[str, str]:
        return {"model_string": str(self.name), "endpoint": self.api_base or "provider default"}

    def _request(self, query: Query) -> dict[str, Any]:
        request: dict[str, Any] = {
            "model": self.name,
            "messages": query.messages,
            "temperature": self.temperature,
            "max_tokens": self.max_tokens,
        }
        if self.thinking_budget is not None:
            request["thinking"] = {"type": "enabled", "budget_tokens": self.thinking_budget}
        return request

    def cache_key(self, query: Query) -> str | None:
        """At temperature 0 an answer is a function of the request: keyed by the model string,
        the endpoint and the whole request, images included."""
        if self.temperature != 0.0:
            return None
        return request_key(str(self.name), self.api_base, self._request(query))

    def complete(self, query: Query) -> Reply:
        return self._call(self._request(query), query.deadline)

    @property
    def endpoint(self) -> str:
        return self.api_base or f"{str(self.name).split('/')[0]} (the provider's endpoint)"

    def _fatal(self, err: BaseException, status: int | None) -> ModelFatalError:
        """The message for a failure no retry can fix: the cause and the setting to change."""
        what = describe_error(err)
        if status in (401, 403):
            var = self.api_key_env or PROVIDER_KEYS.get(str(self.name).split("/")[0])
            fix = (
                f"check the key in the environment variable {var}"
                if var
                else "set model.api_key_env to the variable that holds the server's key"
            )
            cause = "the key was refused" if status == 401 else "the key may not use this model"
        elif status == 404:
            cause = f"model.name={self.name} is not known at {self.endpoint}"
            fix = "check model.name (and model.api_base)"
        else:
            cause = "the request was rejected as invalid"
            fix = "check the model.* settings (model.name, model.max_tokens, model.images)"
        return ModelFatalError(f"{self.id}: {cause} ({what}); {fix}")

    def _call(self, request: dict[str, Any], deadline: float | None = None) -> Reply:
        """Send with retries (:func:`vlmplan.retry.retry`): ``model.num_retries`` of them,
        within ``model.retry_budget_s``, each after a server's ``Retry-After`` or a jittered
        back-off. ``deadline`` (``time.monotonic()``) is the trial's ceiling: no attempt and no
        wait runs past it."""
        litellm = import_litellm()
        fatal = fatal_errors(litellm)
        retryable = (
            *retryable_errors(litellm),
            MalformedResponse,
            EmptyCompletion,
            RequestDeadline,
        )
        kwargs = self._send_kwargs(request)
        start = time.perf_counter()
        queued = [0.0]  # seconds waited for a free slot: not the endpoint's latency
        try:
            return retry(
                self.id,
                lambda: self._attempt(litellm, kwargs, deadline, start, queued),
                lambda err: isinstance(err, retryable) and not isinstance(err, fatal),
                attempts=self.num_retries + 1,
                within_s=self.retry_budget_s,
                first_delay_s=self.backoff_base_s,
                max_delay_s=BACKOFF_MAX_S,
                deadline=deadline,
                asked_wait=self._asked_wait,
                on_retry=self._log_retry,
                on_stop=self._gave_up,
            )
        except ModelServiceError:
            raise  # the retries ran out (:meth:`_gave_up`)
        except fatal as err:
            if not isinstance(err, not_fatal_errors(litellm)):
                raise self._fatal(err, getattr(err, "status_code", None)) from err
            raise ModelServiceError(f"{self.id}: {describe_error(err)}") from err
        except Exception as err:  # not worth retrying, and not the configuration's fault
            raise ModelServiceError(f"{self.id}: {describe_error(err)}") from err

    def _send_kwargs(self, request: dict[str, Any]) -> dict[str, Any]:
        """litellm's arguments: the request, the time-out, no retries of its own, the endpoint
        and its key."""
        kwargs: dict[str, Any] = dict(request, timeout=self.timeout, num_retries=0)
        if self.api_base:
            kwargs["api_base"] = self.api_base
        if self.api_key_env and os.environ.get(self.api_key_env):
            kwargs["api_key"] = os.environ[self.api_key_env]
        elif self.api_base:
            kwargs.setdefault("api_key", "none")  # a local server that checks no key
        return kwargs

    def _attempt(
        self,
        litellm: ModuleType,
        kwargs: dict[str, Any],
        deadline: float | None,
        start: float,
        queued: list[float],
    ) -> Reply:
        """One request, once a slot is free where the job bounds its requests in flight
        (``requests.in_flight_at_most``, under ``trial_workers=auto``), within
        ``model.timeout`` and what is left before the deadline; an empty completion raises
        :class:`EmptyCompletion` (retried). ``queued`` adds up the waits for a slot."""
        slots = request_slots()
        if slots is not None:
            queued[0] += self._take_slot(slots, deadline)
        limit = self.timeout if deadline is None else min(self.timeout, deadline - time.monotonic())
        response = completion_within(
            litellm, kwargs, limit, ended=None if slots is None else slots.release
        )
        text, finish_reason = content_of(response)
        text = redact(text)  # a key echoed by a server is never stored
        usage, notes = usage_of(getattr(response, "usage", None))
        if not text.strip() and usage[1] <= 0:
            raise EmptyCompletion(f"empty completion from {self.endpoint}")
        cost, cost_note = self._cost(litellm, response, usage)
        return Reply(
            text=text,
            prompt_tokens=usage[0],
            completion_tokens=usage[1],
            cost_usd=cost,
            latency_s=time.perf_counter() - start - queued[0],
            notes=(*notes, *cost_note),
            finish_reason=finish_reason,
        )

    def _take_slot(self, slots: threading.BoundedSemaphore, deadline: float | None) -> float:
        """Wait for a free request slot, no longer than the trial's deadline (then
        :class:`RequestDeadline`, as for a reply past it); the seconds waited."""
        begin = time.monotonic()
        wait = None if deadline is None else max(0.0, deadline - begin)
        if not slots.acquire(timeout=wait):
            raise RequestDeadline(
                "no request slot free before the trial's deadline (the process's requests in "
                "flight are bounded under trial_workers=auto: model.max_concurrency)"
            )
        return time.monotonic() - begin

    def _asked_wait(self, err: BaseException) -> float | None:
        """The wait the server's ``Retry-After`` (seconds or an HTTP date) asks for, capped by
        ``model.retry_after_max_s``; None without one (the back-off then)."""
        after = retry_after(err)
        return min(after, self.retry_after_max_s) if after is not None else None

    def _log_retry(self, err: BaseException, tries: int, delay_s: float) -> None:
        log.warning(
            "%s: %s; retry %d/%d in %.1f s",
            self.id,
            describe_error(err),
            tries,
            self.num_retries,
            delay_s,
        )

    def _gave_up(self, stopped: Stopped) -> ModelServiceError:
        """What the trial is told when the retries run out: the attempts or the retry budget
        spent, or the trial's time limit reached."""
        last = stopped.error
        limit = f"{self.id}: the trial's time limit (model.trial_timeout)"
        if stopped.reason == "late":
            return ModelServiceError(
                f"{limit} was reached" + (f" after: {describe_error(last)}" if last else "")
            )
        assert last is not None
        if stopped.reason == "deadline":
            return ModelServiceError(
                f"{limit} comes before the next retry, after: {describe_error(last)}"
            )
        if stopped.reason == "budget":
            log.warning(
                "%s: %s; the next retry (in %.1f s) would pass model.retry_budget_s=%g",
                self.id,
                describe_error(last),
                stopped.delay_s,
                self.retry_budget_s,
            )
        reason = (
            str(last)
            if isinstance(last, (EmptyCompletion, RequestDeadline))
            else describe_error(last)
        )
        return ModelServiceError(f"{self.id}: gave up after {stopped.tries} attempts: {reason}")

    def _cost(
        self, litellm: ModuleType, response: Any, usage: tuple[int, int]
    ) -> tuple[float, list[str]]:
        """The request's price: from the config's prices, else from litellm's table but only at
        the provider's own endpoint (a local server reached as ``openai/<name>`` is not
        OpenAI). Unknown is 0, with a note where a number was refused."""
        if self.price_per_mtok is not None:
            price_in, price_out = self.price_per_mtok
            return (usage[0] * price_in + usage[1] * price_out) / 1e6, []
        if self.api_base:
            return 0.0, []
        try:
            cost = float(litellm.completion_cost(completion_response=response) or 0.0)
        except Exception:
            return 0.0, []
        if not (0.0 <= cost <= MAX_COST_USD):
            return 0.0, [f"cost {cost!r} USD refused as absurd (recorded as 0, unknown)"]
        return cost, []
