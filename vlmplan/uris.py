"""Where a store is, said one way: file URIs that mean their path, one spelling per store for
the locks, and no credential in anything shown or written.

- A SQLite URI is built from its path quoted (:func:`sqlite_uri`), so a folder named ``q?x=1``,
  ``pct%41x`` or ``exp%20a`` is that folder, and read back by SQLAlchemy's own parser
  (:func:`sqlite_path`), so the locks beside the database are beside the file SQLAlchemy opens.
- :func:`identity` is the spelling the locks key on: ``http://127.0.0.1:5000`` and
  ``http://localhost:5000/`` are one server, a relative and an absolute path one file.
- :func:`redact` hides the password of ``http://user:pass@host`` (and ``password=`` query
  values) in every message; :func:`take_credentials` moves them from the command line into
  MLflow's own variables before Hydra writes its files.
"""

from __future__ import annotations

import os
import re
import socket
import urllib.parse
from pathlib import Path

SQLITE = "sqlite:///"
_LOOPBACK = {"localhost", "127.0.0.1", "::1", "0.0.0.0", "ip6-localhost", "[::1]"}
_DEFAULT_PORTS = {"http": 80, "https": 443, "postgresql": 5432, "mysql": 3306}
_SECRET_QUERY = re.compile(r"(?i)((?:^|[?&;])(?:password|passwd|pwd|token|secret)=)[^&;#]*")
HIDDEN = "***"


def sqlite_uri(path: str | Path) -> str:
    """The SQLite URI of a file: its absolute path, percent-quoted (``?``, ``%``, ``#``, spaces
    and every other character that a URI would read otherwise)."""
    return SQLITE + urllib.parse.quote(str(Path(path).expanduser().absolute()), safe="/")


def sqlite_path(uri: str) -> Path | None:
    """The file a ``sqlite://`` URI opens, as SQLAlchemy reads it (None for other stores)."""
    if not uri.startswith("sqlite:"):
        return None
    from sqlalchemy.engine import make_url

    database = make_url(uri).database
    return Path(database) if database and database != ":memory:" else None


def default_uri() -> str:
    """``mlflow.db`` in the directory the command runs from."""
    return sqlite_uri(Path.cwd() / "mlflow.db")


def resolve_uri(configured: str | None = None, explicit: str | None = None) -> str:
    """The store: ``explicit`` (a command-line option) if given, else ``MLFLOW_TRACKING_URI``,
    else ``configured`` (``tracking.uri``, ``model.tracking_uri``), else ``mlflow.db`` in the
    directory the command runs from (the environment overrides the config)."""
    return explicit or os.environ.get("MLFLOW_TRACKING_URI") or configured or default_uri()


def store_exists(uri: str) -> bool:
    """False only for a SQLite file that is not there (a server is asked when used)."""
    path = sqlite_path(uri)
    return path is None or path.exists()


def _host(host: str) -> str:
    host = host.lower().strip("[]")
    if host in _LOOPBACK or host.startswith("127.") or host == socket.gethostname().lower():
        return "localhost"
    return host


def identity(uri: str) -> str:
    """One spelling per store: the resolved file of a SQLite store; for a server, the scheme
    (without a database driver: ``postgresql+psycopg2`` is ``postgresql``) and host in lower
    case, a loopback name as ``localhost``, the port written out, no credentials, no trailing
    ``/``. What the locks are keyed on."""
    path = sqlite_path(uri)
    if path is not None:
        return SQLITE + str(path.resolve())
    parts = urllib.parse.urlsplit(uri)
    scheme = parts.scheme.lower().split("+")[0]  # a database's driver is not another store
    if not parts.netloc:  # a database by its socket (postgresql+psycopg2:///m?host=/run/...)
        return urllib.parse.urlunsplit((scheme, "", parts.path.rstrip("/"), parts.query, ""))
    port = parts.port or _DEFAULT_PORTS.get(scheme)
    netloc = _host(parts.hostname or "") + (f":{port}" if port else "")  # no user: one store
    return urllib.parse.urlunsplit((scheme, netloc, parts.path.rstrip("/"), parts.query, ""))


def credentials(uri: str) -> tuple[str, str | None, str | None]:
    """``(uri without its user and password, user, password)``."""
    parts = urllib.parse.urlsplit(uri)
    if parts.username is None and parts.password is None:
        return uri, None, None
    netloc = parts.netloc.rsplit("@", 1)[1]
    bare = urllib.parse.urlunsplit(parts._replace(netloc=netloc))
    user = urllib.parse.unquote(parts.username or "")
    password = urllib.parse.unquote(parts.password) if parts.password is not None else None
    return bare, user, password


def redact(text: str) -> str:
    """``text`` with the password of every URI in it hidden (``user:***@host``), and the values
    of ``password=``-like query parameters."""
    text = re.sub(r"(://[^\s/@:]*):[^\s/]*@", rf"\1:{HIDDEN}@", text)  # to the last @
    return _SECRET_QUERY.sub(rf"\1{HIDDEN}", text)


def register_uri_secrets(uri: str) -> None:
    """The password (and user:password) of ``uri`` become secrets the log redaction removes
    from any library's message."""
    from vlmplan.credentials import register_secret

    _, user, password = credentials(uri)
    if password:
        register_secret(password)
        register_secret(f"{user}:{password}")


def take_credentials(argv: list[str]) -> list[str]:
    """``argv`` with the user and password of a tracking server's ``tracking.uri=`` override
    (quoted or not, each value of a sweep's list) moved into MLflow's
    ``MLFLOW_TRACKING_USERNAME`` and ``MLFLOW_TRACKING_PASSWORD`` (where not set already), so
    neither reaches Hydra's files, the config recorded in MLflow or the log. A database URI
    keeps its credentials (MLflow reads those variables for HTTP only); its password is
    registered for the log redaction and shown as ``***`` in vlmplan's messages."""
    register_uri_secrets(os.environ.get("MLFLOW_TRACKING_URI", ""))
    out = []
    for arg in argv:
        name, sep, value = arg.partition("=")
        if sep and name.lstrip("+~") == "tracking.uri":
            arg = f"{name}={','.join(_take(v) for v in value.split(','))}"
        out.append(arg)
    return out


def _take(value: str) -> str:
    quote = value[:1] if value[:1] in ("'", '"') and value[-1:] == value[:1] else ""
    uri = value[1:-1] if quote else value
    bare, user, password = credentials(uri)
    if password is None and not user:
        return value
    register_uri_secrets(uri)
    if not uri.lower().startswith(("http://", "https://")):
        return value
    os.environ.setdefault("MLFLOW_TRACKING_USERNAME", user or "")
    if password is not None:
        os.environ.setdefault("MLFLOW_TRACKING_PASSWORD", password)
    return f"{quote}{bare}{quote}"


FILE_STORE_REFUSED = (
    "a folder of files (MLflow's file store), which MLflow 3 refuses for tracking and vlmplan "
    "does not use; allowed: sqlite:///path/to/mlflow.db, or http(s)://host:port of a tracking "
    "server"
)


def file_store(uri: str) -> bool:
    """A URI MLflow would read as a folder of files (``file:``, or a bare path such as
    ``./mlruns``): its file store, refused by the pipeline and the analysis alike."""
    scheme = urllib.parse.urlsplit(uri).scheme
    return scheme in ("", "file") or (len(scheme) == 1 and uri[1:3] == ":\\")
