"""A stand-in for a model behind an API: an OpenAI-compatible server on 127.0.0.1 that answers
every request after ``--delay`` seconds with the oracle's plan for the prompt it was sent.

    python bench/apiserver.py --delay 2 --answers answers.json --port-file port.txt
    python bench/apiserver.py --make-answers answers.json --tasks cube_easy \
        --planners cl_full --trials 16

The answers are made by running the oracle's trials in-process (``--make-answers``): every
prompt it was asked, with the reply it gave. A litellm trial answered with them takes the
oracle's path exactly (the simulation is deterministic), so its queries, motion, renders and
records are those of a real trial; only the model's thinking is replaced by the wait.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections.abc import Iterable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def make_answers(tasks: Iterable[str], planners: Iterable[str], trials: int) -> dict[str, str]:
    """Prompt text -> the oracle's reply, over the trials of every task and planner."""
    sys.path.insert(0, str(ROOT))
    from tests.conftest import compose_config
    from vlmplan.models import build_model
    from vlmplan.models.configs import OracleConfig
    from vlmplan.planners import build_planner
    from vlmplan.planning.loop import TrialRunner
    from vlmplan.tasks import get_task

    answers: dict[str, str] = {}
    for task_id in tasks:
        task = get_task(task_id)
        model = build_model(OracleConfig(id="oracle"), None)
        for name in planners:
            planner = build_planner(compose_config([f"planner={name}"]).planner)
            runner = TrialRunner(task, model, planner)
            for index in range(trials):
                record, _ = runner.run(index)
                for query in record.queries:
                    answers.setdefault(query.prompt, query.response)
            runner.close()
    return answers


def _prompt_of(body: dict) -> str:
    content = body["messages"][-1]["content"]
    if isinstance(content, str):
        return content
    return "".join(part.get("text", "") for part in content if part.get("type") == "text")


def completion(text: str) -> dict:
    return {
        "id": "chatcmpl-bench",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": "bench",
        "choices": [
            {"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}
        ],
        "usage": {"prompt_tokens": 1000, "completion_tokens": 100, "total_tokens": 1100},
    }


class AnswerServer:
    """The server: ``answers`` by prompt, each after ``delay`` seconds; a prompt it does not
    know gets an empty plan (the trial then ends, counted as the model's failure)."""

    def __init__(self, answers: dict[str, str], delay: float, port: int = 0) -> None:
        self.answers = answers
        self.delay = delay
        self.requests = 0
        self.unknown = 0
        self.first_at: float | None = None  # time.time() of the first request
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"  # keep-alive, as a provider's endpoint

            def log_message(self, *args):
                return

            def do_POST(self):
                raw = self.rfile.read(int(self.headers.get("Content-Length", 0)))
                text = server.answers.get(_prompt_of(json.loads(raw)))
                with server._lock:
                    if server.first_at is None:
                        server.first_at = time.time()
                    server.requests += 1
                    server.unknown += text is None
                time.sleep(server.delay)
                data = json.dumps(completion(text or '{"Full Plan": []}')).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", port), Handler)
        self.httpd.daemon_threads = True
        self.httpd.request_queue_size = 256

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def __enter__(self) -> AnswerServer:
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--delay", type=float, default=2.0)
    parser.add_argument("--answers", type=Path, help="the answers file to serve")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--port-file", type=Path, help="where to write the port once listening")
    parser.add_argument("--make-answers", type=Path, help="write an answers file and exit")
    parser.add_argument("--tasks", default="cube_easy")
    parser.add_argument("--planners", default="cl_full")
    parser.add_argument("--trials", type=int, default=16)
    args = parser.parse_args()
    if args.make_answers:
        answers = make_answers(args.tasks.split(","), args.planners.split(","), args.trials)
        args.make_answers.write_text(json.dumps(answers), encoding="utf-8")
        return
    answers = json.loads(args.answers.read_text(encoding="utf-8")) if args.answers else {}
    with AnswerServer(answers, args.delay, args.port) as server:
        if args.port_file:
            args.port_file.write_text(str(server.httpd.server_address[1]))
        print(f"answering at {server.url}/v1 after {args.delay} s", flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass


if __name__ == "__main__":
    main()
