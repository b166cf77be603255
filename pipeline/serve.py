"""A read-only static file server for one folder (the viewer's site), on 127.0.0.1 by default.

It answers GET and HEAD for regular files inside its folder and nothing else: a path with a
`..` segment (plain or percent-encoded), a backslash, a NUL, an absolute or drive path after
decoding, a symbolic link that leads out of the folder, a directory (no listings; `/` is
`index.html`) or a missing file is 404; other methods are 405."""

from __future__ import annotations

import errno
import mimetypes
import posixpath
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import unquote, urlsplit

from .errors import UsageError

TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
         ".json": "application/json", ".glb": "model/gltf-binary", ".png": "image/png", ".jpg": "image/jpeg",
         ".txt": "text/plain; charset=utf-8", ".yaml": "text/plain; charset=utf-8"}


def resolve(root: Path, raw_path: str) -> Path | None:
    """The file under `root` a request path names, or None (→ 404)."""
    path = urlsplit(raw_path).path
    # Decode until stable: %252e%252e is %2e%2e after one round and '..' after two.
    for _ in range(4):
        decoded = unquote(path)
        if decoded == path:
            break
        path = decoded
    else:
        return None
    if "\\" in path or "\x00" in path or not path.startswith("/"):
        return None
    parts = [p for p in path.split("/") if p]
    if any(p in (".", "..") or ":" in p for p in parts):
        return None
    rel = posixpath.join(*parts) if parts else "index.html"
    base = root.resolve()
    target = (base / rel).resolve()
    if target != base and base not in target.parents:
        return None
    return target if target.is_file() else None


class _Handler(BaseHTTPRequestHandler):
    server_version = "garment-viewer"
    sys_version = ""
    root: Path = Path(".")

    def log_message(self, format, *args):  # noqa: A002 - the base class's name
        pass

    def _send(self, head_only: bool) -> None:
        target = resolve(self.root, self.path)
        if target is None:
            self.send_error(HTTPStatus.NOT_FOUND, "not found")
            return
        data = target.read_bytes()
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", TYPES.get(target.suffix.lower())
                         or mimetypes.guess_type(target.name)[0] or "application/octet-stream")
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if not head_only:
            self.wfile.write(data)

    def do_GET(self):  # noqa: N802 - http.server's naming
        self._send(False)

    def do_HEAD(self):  # noqa: N802
        self._send(True)

    def _refuse(self):
        self.send_error(HTTPStatus.METHOD_NOT_ALLOWED, "read-only")

    do_POST = do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _refuse


class SiteServer:
    """Serve `root` on (host, port); port 0 picks a free one. `url` says where."""

    def __init__(self, root: Path, host: str = "127.0.0.1", port: int = 8765):
        handler = type("Handler", (_Handler,), {"root": Path(root)})
        try:
            self.httpd = ThreadingHTTPServer((host, port), handler)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise UsageError(f"--port {port}: port {port} on {host} is in use; give a free one with --port") from None
            raise UsageError(f"--host {host}: cannot listen there ({exc.strerror or exc}); give an address of "
                             f"this machine, e.g. 127.0.0.1") from None
        self.httpd.daemon_threads = True
        self.host, self.port = self.httpd.server_address[:2]
        self.url = f"http://{'[' + self.host + ']' if ':' in str(self.host) else self.host}:{self.port}/"
        self._thread: threading.Thread | None = None

    def set_root(self, root: Path) -> None:
        """Serve `root` from now on (the port can be held before the folder exists)."""
        self.httpd.RequestHandlerClass.root = Path(root)

    def start(self) -> "SiteServer":
        """Serve in a background thread (tests)."""
        self._thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.httpd.serve_forever()

    def close(self) -> None:
        self.httpd.shutdown() if self._thread else None
        self.httpd.server_close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()
