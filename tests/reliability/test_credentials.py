"""Keys from the environment or a .env file; redaction of text and log records."""

from __future__ import annotations

import logging

import pytest

from vlmplan.credentials import (
    REDACTED,
    EnvFileError,
    RedactingFilter,
    load_env_file,
    redact,
    secret_values,
)

KEY = "sk-test-0123456789abcdef"


def test_env_file_sets_what_the_environment_lacks(tmp_path, monkeypatch):
    monkeypatch.delenv("VLMPLAN_T_API_KEY", raising=False)
    monkeypatch.setenv("VLMPLAN_T_TOKEN", "from-the-environment")
    env = tmp_path / ".env"
    env.write_text(f"# keys\nexport VLMPLAN_T_API_KEY='{KEY}'\n\nVLMPLAN_T_TOKEN=from-the-file\n")
    assert load_env_file(env) == (["VLMPLAN_T_API_KEY"], [])
    import os

    assert os.environ["VLMPLAN_T_API_KEY"] == KEY
    assert os.environ["VLMPLAN_T_TOKEN"] == "from-the-environment"  # the environment wins
    monkeypatch.delenv("VLMPLAN_T_API_KEY")


def test_bad_env_files_name_the_line_never_the_value(tmp_path):
    env = tmp_path / ".env"
    env.write_text(f"GOOD=1\n{KEY}\n")
    with pytest.raises(EnvFileError, match="line 2") as err:
        load_env_file(env)
    assert KEY not in str(err.value)
    with pytest.raises(EnvFileError, match="cannot read"):
        load_env_file(tmp_path / "absent.env")


def test_redaction_of_credential_like_variables(monkeypatch):
    monkeypatch.setenv("SOME_PROVIDER_API_KEY", KEY)
    monkeypatch.setenv("SHORT_TOKEN", "abc")  # too short to be a credential: left alone
    monkeypatch.setenv("VLMPLAN_T_NUMBERS", "zyxwvutsrqponmlk")  # not a key by name
    assert KEY in secret_values() and "abc" not in secret_values()
    assert redact(f"Bearer {KEY} abc") == f"Bearer {REDACTED} abc"
    assert redact("zyxwvutsrqponmlk") == "zyxwvutsrqponmlk"


def test_log_records_are_redacted_on_the_handler(monkeypatch):
    monkeypatch.setenv("SOME_PROVIDER_API_KEY", KEY)
    seen: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            seen.append(self.format(record))

    handler = Keep()
    handler.addFilter(RedactingFilter())
    logger = logging.getLogger("vlmplan.test.child")  # a child: its records propagate
    logging.getLogger().addHandler(handler)
    try:
        logger.warning("request with %s failed", KEY)
        try:
            raise RuntimeError(f"echo {KEY}")
        except RuntimeError:
            logger.exception("boom")
    finally:
        logging.getLogger().removeHandler(handler)
    assert seen and not any(KEY in line for line in seen)
    assert REDACTED in seen[0] and "RuntimeError" in seen[1]
