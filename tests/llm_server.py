"""A scripted OpenAI-compatible server on 127.0.0.1 for tests (stdlib only).

``POST /v1/chat/completions`` answers from a script, one action per request, in order:

* a string: a normal completion whose message content is the string;
* :func:`status` (e.g. 429, 500, 401): an error reply in OpenAI's error format;
* :func:`delay`: wait, then answer the wrapped action (a delay longer than the client's timeout is a timeout);
* :func:`raw`: a 200 reply with a body that is not a completion;
* :func:`cut`: a reply that stopped at the token budget (``finish_reason: "length"``);
* :func:`endless`: a reply that never ends: chunks keep coming until the client closes the connection,
  as a server does that ignores ``max_tokens`` or keeps generating for a client that gave up
  (``disconnects`` records when the server noticed, and how many chunks it had sent).

A request with ``"stream": true`` is answered as server-sent events, one chunk per word, with a usage chunk
when ``stream_options.include_usage`` asks for one. ``model_id`` is the model the server reports in
``/models`` and in its replies (``None``: it echoes the requested name); change it to swap the model behind
an alias. A ``responder(body) -> action`` serves requests once the script is used up (to route by prompt
content). With neither, the server answers 500 "script exhausted". Every request body is kept in
``requests``.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclass
class Status:
    code: int
    message: str = ""
    headers: dict = field(default_factory=dict)


@dataclass
class Delay:
    seconds: float
    then: object


@dataclass
class Raw:
    body: str
    code: int = 200


def status(code: int, message: str = "", retry_after: float | None = None) -> Status:
    headers = {"retry-after": str(retry_after)} if retry_after is not None else {}
    return Status(code, message or f"scripted status {code}", headers)


def delay(seconds: float, then: object) -> Delay:
    return Delay(seconds, then)


def raw(body: str, code: int = 200) -> Raw:
    return Raw(body, code)


@dataclass
class Cut:
    text: str


@dataclass
class Endless:
    chunk_delay_s: float = 0.02


@dataclass
class KeepAlive:
    seconds: float


def keep_alive(seconds: float) -> KeepAlive:
    """A stream that sends only SSE comments (``: ping``) for ``seconds``, then ends without a reply."""
    return KeepAlive(seconds)


def error_event(message: str) -> Raw:
    """A stream whose one event is an error (as llama.cpp and vLLM report a failure mid-reply)."""
    return Raw(f'data: {{"error": {{"message": "{message}", "type": "server_error"}}}}\n\n', code=200)


def cut(text: str) -> Cut:
    return Cut(text)


def endless(chunk_delay_s: float = 0.02) -> Endless:
    return Endless(chunk_delay_s)


def _chunk(model: str, content: str | None = None, finish: str | None = None, usage: dict | None = None) -> bytes:
    choices = (
        []
        if usage is not None
        else [{"index": 0, "delta": {"content": content} if content else {}, "finish_reason": finish}]
    )
    event = {
        "id": "chatcmpl-scripted",
        "object": "chat.completion.chunk",
        "created": int(time.time()),
        "model": model,
        "system_fingerprint": "fp_scripted",
        "choices": choices,
    }
    if usage is not None:
        event["usage"] = usage
    return f"data: {json.dumps(event)}\n\n".encode()


def completion(
    text: str, model: str, prompt_tokens: int = 100, completion_tokens: int | None = None, finish: str = "stop"
) -> dict:
    return {
        "id": "chatcmpl-scripted",
        "object": "chat.completion",
        "created": int(time.time()),
        "model": model,
        "system_fingerprint": "fp_scripted",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": finish}],
        "usage": {
            "prompt_tokens": prompt_tokens,
            "completion_tokens": completion_tokens if completion_tokens is not None else max(1, len(text) // 4),
            "total_tokens": prompt_tokens + (completion_tokens or max(1, len(text) // 4)),
        },
    }


class ScriptedServer:
    """Use as a context manager; ``url`` is the base URL to give the client (ends in ``/v1``)."""

    def __init__(
        self,
        script: list | None = None,
        responder: Callable[[dict], object] | None = None,
        api_key: str | None = None,
    ) -> None:
        self.script = list(script or [])
        self.responder = responder
        self.api_key = api_key
        self.requests: list[dict] = []
        self.headers: list[dict] = []
        self.model_id: str | None = None
        self.disconnects: list[dict] = []  # endless replies the client closed: {"chunks", "noticed_s"}
        self._lock = threading.Lock()
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:  # keep test output clean
                pass

            def _send(self, code: int, body: str, headers: dict | None = None, kind: str = "application/json") -> None:
                data = body.encode()
                try:
                    self.send_response(code)
                    self.send_header("content-type", kind)
                    self.send_header("content-length", str(len(data)))
                    for k, v in (headers or {}).items():
                        self.send_header(k, v)
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout test)
                    pass

            def _open_events(self) -> None:
                """Headers of a server-sent-event reply that ends when the connection closes."""
                self.send_response(200)
                self.send_header("content-type", "text/event-stream")
                self.send_header("connection", "close")
                self.end_headers()
                self.close_connection = True

            def _stream(
                self, model: str, words: list[str] | None, finish: str, body: dict, delay_s: float = 0.0
            ) -> None:
                """Server-sent events; ``words`` None: endless, until the client leaves."""
                try:
                    self._open_events()
                    t0, sent = time.monotonic(), 0
                    while words is None or sent < len(words):
                        word = "tok " if words is None else words[sent] + (" " if sent + 1 < len(words) else "")
                        self.wfile.write(_chunk(model, word))
                        self.wfile.flush()
                        sent += 1
                        if delay_s:
                            time.sleep(delay_s)
                    self.wfile.write(_chunk(model, finish=finish))
                    if (body.get("stream_options") or {}).get("include_usage"):
                        usage = {"prompt_tokens": 100, "completion_tokens": sent, "total_tokens": 100 + sent}
                        self.wfile.write(_chunk(model, usage=usage))
                    self.wfile.write(b"data: [DONE]\n\n")
                    self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):
                    with server._lock:
                        server.disconnects.append({"chunks": sent, "noticed_s": time.monotonic() - t0})

            def _pings(self, seconds: float) -> None:
                try:
                    self._open_events()
                    end = time.monotonic() + seconds
                    while time.monotonic() < end:
                        self.wfile.write(b": ping\n\n")
                        self.wfile.flush()
                        time.sleep(0.05)
                except (BrokenPipeError, ConnectionResetError):
                    with server._lock:
                        server.disconnects.append({"chunks": 0, "noticed_s": seconds})

            def do_GET(self) -> None:
                if self.path.rstrip("/").endswith("/models"):
                    entry = {"id": server.model_id or "scripted", "object": "model", "owned_by": "scripted"}
                    self._send(200, json.dumps({"object": "list", "data": [entry]}))
                else:
                    self._send(404, json.dumps({"error": {"message": "not found"}}))

            def do_POST(self) -> None:
                length = int(self.headers.get("content-length", 0))
                body = json.loads(self.rfile.read(length) or b"{}")
                if not self.path.endswith("/chat/completions"):
                    self._send(404, json.dumps({"error": {"message": f"no route {self.path}"}}))
                    return
                with server._lock:
                    server.requests.append(body)
                    server.headers.append(dict(self.headers))
                    if server.api_key is not None and self.headers.get("authorization") != f"Bearer {server.api_key}":
                        action = Status(401, "Incorrect API key provided")
                    elif server.script:
                        action = server.script.pop(0)
                    elif server.responder is not None:
                        action = server.responder
                    else:
                        action = Status(500, "script exhausted")
                if callable(action):
                    action = action(body)
                while isinstance(action, Delay):
                    time.sleep(action.seconds)
                    action = action.then
                model = server.model_id or body.get("model", "scripted")
                streamed = bool(body.get("stream"))
                if isinstance(action, Status):
                    err = {"error": {"message": action.message, "type": "scripted", "code": action.code}}
                    self._send(action.code, json.dumps(err), action.headers)
                elif isinstance(action, Raw):
                    self._send(action.code, action.body, kind="text/event-stream" if streamed else "application/json")
                elif isinstance(action, KeepAlive):
                    self._pings(action.seconds)
                elif isinstance(action, Endless):
                    if not streamed:  # an unstreamed endless reply: hold the request, never answer
                        time.sleep(3600)
                    self._stream(model, None, "length", body, action.chunk_delay_s)
                elif streamed:
                    text, finish = (action.text, "length") if isinstance(action, Cut) else (str(action), "stop")
                    self._stream(model, text.split(" "), finish, body)
                elif isinstance(action, Cut):
                    self._send(200, json.dumps(completion(action.text, model, finish="length")))
                else:
                    self._send(200, json.dumps(completion(str(action), model)))

        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._httpd.daemon_threads = True
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)

    @property
    def url(self) -> str:
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}/v1"

    def __enter__(self) -> ScriptedServer:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._httpd.shutdown()
        self._httpd.server_close()

    def user_messages(self, i: int) -> list[str]:
        return [m["content"] for m in self.requests[i]["messages"] if m["role"] == "user"]


# ---------------------------------------------------------------------------------------------- canned replies
def paper_sources(mode: str = "robot") -> tuple[str, str]:
    """The reference functions (bundled ``paper-robot`` / ``paper``) as a model would return them."""
    from lamarl.functions.bundle import read_sources, resolve_bundle

    policy, reward = read_sources(resolve_bundle("paper-robot" if mode == "robot" else "paper"))
    return policy, reward


ANALYSIS_JSON = {
    "constraints": [
        {"name": "entering the target region", "kind": "basic"},
        {"name": "collision avoidance", "kind": "basic"},
        {"name": "synchronization with neighbors", "kind": "basic"},
        {"name": "exploration of unoccupied cells", "kind": "complex"},
    ],
    "basic_skills": ["movement towards the target region", "collision avoidance", "synchronization with neighbors"],
    "key_sub_goals": ["within the target region", "no collision", "at the interior of the unoccupied cells"],
}


def analysis_reply() -> str:
    return "1. The robots must ...\n2. ...\n\n```json\n" + json.dumps(ANALYSIS_JSON, indent=1) + "\n```"


def code_reply(policy: str | None = None, reward: str | None = None, *, think: bool = False) -> str:
    p, r = paper_sources()
    body = f"Here are the functions.\n\n```python\nimport numpy as np\n\n{policy or p}\n\n{reward or r}```\n"
    return ("<think>I should write the policy first.</think>\n" if think else "") + body


def official_reply(policy: str | None = None, reward: str | None = None) -> str:
    p, r = paper_sources()
    plan = {"key_task_sub_goal": ANALYSIS_JSON["key_sub_goals"], "basic_capabilities": ANALYSIS_JSON["basic_skills"]}
    return (
        "### Reasoning\n1. constraints ...\n5. interior: compare with the centroid.\n\n### Code\n"
        f"```python\n{reward or r}\n\n{policy or p}\n```\n\n```json\n{json.dumps(plan)}\n```\n"
    )


def review_reply(policy_ok: bool = True, reward_ok: bool = True, issue: str = "") -> str:
    verdict = {
        "policy_ok": policy_ok,
        "missing_skills": [] if policy_ok else ["collision avoidance"],
        "policy_issues": [issue] if (issue and not policy_ok) else [],
        "reward_ok": reward_ok,
        "missing_sub_goals": [] if reward_ok else ["no collision"],
        "reward_issues": [issue] if (issue and not reward_ok) else [],
    }
    return "```json\n" + json.dumps(verdict) + "\n```"


def official_review_reply(policy_ok: str = "true", reward_ok: str = "true") -> str:
    out = {
        "review_output": [
            {"is_policy_function_ok": policy_ok, "description": "implements attraction, repulsion, sync"},
            {"is_reward_function_ok": reward_ok, "description": "checks the three sub-goals"},
        ]
    }
    return "```json\n" + json.dumps(out) + "\n```"
