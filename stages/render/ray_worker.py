"""The real-time renderer's ray queries in a child process.

Open3D's `RaycastingScene` holds the GIL for a whole query, so a ray cast in the renderer's
geometry thread stops its neural thread between every two torch operations for as long as Embree
traces. The same queries in a child process (a `MeshCaster` of its own on the same triangles) run
beside the neural pass, and can be started a frame ahead (`GeometryPass.prefetch`). Requests are
answered in the order they were sent: `submit` returns a ticket at once, `result` waits for that
ticket's answer; results are the `MeshCaster` methods' own, bit for bit.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import weakref
from multiprocessing.connection import Connection

import numpy as np


def trace(caster, origins: np.ndarray, dirs: np.ndarray, nthreads: int, smooth: bool, light_pos: np.ndarray,
          is_point: np.ndarray, offset: float) -> tuple[dict, np.ndarray | None]:
    """The hits of rays from `origins` along `dirs` (`MeshCaster.cast_hits`) and, for the lights
    given, the hits' shadow-ray visibility (`MeshCaster.visibility`, (R, L); None for none)."""
    hits = caster.cast_hits(origins, dirs, nthreads, smooth=smooth)
    if not len(light_pos) or not len(hits["pix"]):
        return hits, None
    points = np.broadcast_to(origins, dirs.shape)[hits["pix"]] + hits["t"][:, None] * dirs[hits["pix"]]
    return hits, caster.visibility(points, hits["normal"], light_pos, is_point, offset, nthreads=nthreads)


# The child's entry: the parent's import path first (the child must import the same `stages`),
# then the mesh, then queries until None or the parent's end of the pipe closes.
_BOOT = ("import sys\n"
         "from multiprocessing.connection import Connection\n"
         "rx, tx = Connection(int(sys.argv[1]), writable=False), Connection(int(sys.argv[2]), readable=False)\n"
         "sys.path[:0] = rx.recv()\n"
         "from stages.render.ray_worker import serve\n"
         "serve(rx, tx)\n")


def serve(rx, tx) -> None:
    from ..raycast import MeshCaster

    vertices, faces, smoothing = rx.recv()
    caster = MeshCaster(vertices, faces, smoothing)
    calls = {"cast_hits": caster.cast_hits, "visibility": caster.visibility,
             "trace": lambda *a, **k: trace(caster, *a, **k)}
    while True:
        try:
            msg = rx.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        name, args, kwargs = msg
        try:
            answer = (True, calls[name](*args, **kwargs))
        except Exception as exc:  # sent back and raised in the caller, which names the query
            answer = (False, f"{name}: {type(exc).__name__}: {exc}")
        try:
            tx.send(answer)
        except (BrokenPipeError, OSError):
            return


def _stop(tx, rx, proc) -> None:
    try:
        tx.send(None)
    except (OSError, ValueError):
        pass
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    tx.close()
    rx.close()


class _Answers:
    """Answers by ticket, filled by the reader thread (which holds this, not the worker, so that
    a worker nobody uses any more is collected and its process stopped)."""

    def __init__(self):
        self.ready = threading.Condition()
        self.by_ticket: dict = {}
        self.dropped: set = set()
        self.ended = False


def _read(conn, answers: _Answers) -> None:
    received = 0
    while True:
        try:
            answer = conn.recv()
        except (EOFError, OSError):
            break
        received += 1
        with answers.ready:
            if received in answers.dropped:
                answers.dropped.discard(received)
            else:
                answers.by_ticket[received] = answer
            answers.ready.notify_all()
    with answers.ready:
        answers.ended = True
        answers.ready.notify_all()


class RayWorker:
    """A child process answering `cast_hits`, `visibility` and `trace` queries on `caster`'s
    triangles. A reader thread takes the answers as they come, so that a large request never
    waits on an answer nobody reads. Stopped by `close()`, or when the object is collected or the
    interpreter exits."""

    def __init__(self, caster):
        # A plain subprocess, not multiprocessing's: a stage runs in a daemonic process, which
        # multiprocessing does not let have children.
        from_parent, to_child = os.pipe()
        from_child, to_parent = os.pipe()
        self._proc = subprocess.Popen([sys.executable, "-c", _BOOT, str(from_parent), str(to_parent)],
                                      pass_fds=(from_parent, to_parent), stdin=subprocess.DEVNULL)
        os.close(from_parent)
        os.close(to_parent)
        self._tx = Connection(to_child, readable=False)
        self._rx = Connection(from_child, writable=False)
        self._finalizer = weakref.finalize(self, _stop, self._tx, self._rx, self._proc)
        self._tx.send([p for p in sys.path if p])
        self._tx.send((np.asarray(caster.vertices), np.asarray(caster.faces), caster.smoothing))
        self._sent = 0
        self._answers = _Answers()
        threading.Thread(target=_read, args=(self._rx, self._answers), daemon=True, name="ray-worker-reader").start()

    def alive(self) -> bool:
        return self._proc.poll() is None

    def submit(self, name: str, *args, **kwargs) -> int:
        """Send a query (a `MeshCaster` method's name, or "trace") and return its ticket."""
        with self._answers.ready:
            self._sent += 1
            ticket = self._sent
        try:
            self._tx.send((name, args, kwargs))
        except (BrokenPipeError, OSError):
            pass  # the process has ended: `result` says so
        return ticket

    def result(self, ticket: int):
        """The answer to `ticket`, once it has come."""
        a = self._answers
        with a.ready:
            while ticket not in a.by_ticket:
                if a.ended:
                    raise RuntimeError(f"the ray-casting process ended unexpectedly (exit code {self._proc.poll()}); "
                                       "render again")
                a.ready.wait()
            ok, value = a.by_ticket.pop(ticket)
        if not ok:
            raise RuntimeError(f"a ray query failed in the ray-casting process: {value}")
        return value

    def drop(self, ticket: int) -> None:
        """Forget a ticket's answer (discarded when it arrives)."""
        with self._answers.ready:
            if self._answers.by_ticket.pop(ticket, None) is None:
                self._answers.dropped.add(ticket)

    def call(self, name: str, *args, **kwargs):
        return self.result(self.submit(name, *args, **kwargs))

    def close(self) -> None:
        self._finalizer()


_WORKERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def worker_for(caster) -> RayWorker:
    """The ray worker of a `MeshCaster`, started on first use and shared by every renderer of
    that caster (one child process, started once: about two seconds)."""
    worker = _WORKERS.get(caster)
    if worker is None or not worker.alive():
        worker = _WORKERS[caster] = RayWorker(caster)
    return worker
