"""A request whose HTTP framing cannot be read (a bad request line or header, a Content-Length
that is no number or given twice, a broken chunked body) is refused by uvicorn's parser before
the app sees it; its answer is a problem document here, as every other error of the API is
(uvicorn's was a text/plain 400, "Invalid HTTP request received.").

``ProblemHTTPProtocol`` is uvicorn's own protocol (``auto``: httptools where installed, else
h11), parsing as it does, with only that answer replaced. Every way the API is served runs it:
``mslnet api`` (the image's command), ``mslnet serve`` and the tests (``HTTP_PROTOCOL``)."""

from __future__ import annotations

from uvicorn.protocols.http.auto import AutoHTTPProtocol

from service.errors import PROBLEM_MEDIA_TYPE, ApiCode, problem

#: uvicorn's ``http`` setting (its ``--http``) that serves the API
HTTP_PROTOCOL = "service.framing:ProblemHTTPProtocol"
#: the refusal, the same for every such request: the parser says no more (uvicorn's message is
#: one line for all of them), and what follows the fault on the connection cannot be trusted
DETAIL = (
    "the request's HTTP framing cannot be read (its request line, a header, Content-Length or "
    "a chunked body); the connection is closed: send it again, well formed"
)


def _refusal(default_headers: list[tuple[bytes, bytes]]) -> bytes:
    body = problem(400, ApiCode.BAD_REQUEST, DETAIL).body
    lines = [b"HTTP/1.1 400 Bad Request"]
    lines += [name + b": " + value for name, value in default_headers]  # date, server
    lines += [
        b"content-type: " + PROBLEM_MEDIA_TYPE.encode(),
        b"content-length: " + str(len(body)).encode(),
        b"x-content-type-options: nosniff",
        b"connection: close",
    ]
    return b"\r\n".join(lines) + b"\r\n\r\n" + body


class ProblemHTTPProtocol(AutoHTTPProtocol):
    """uvicorn's HTTP protocol, whose 400 to a request it cannot parse is a problem document."""

    def send_400_response(self, msg: str) -> None:
        cycle = getattr(self, "cycle", None)
        if cycle is None or not cycle.response_started:  # else the answer is under way: cut it
            self.transport.write(_refusal(self.server_state.default_headers))
        self.transport.close()
