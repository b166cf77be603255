"""Runs one peer (a plain library baseline a stage declares in `Stage.peers`) in its own process,
for `pipeline bench`: `python -m pipeline.peer_runner REQUEST.json` prints the peer's metrics as
one JSON object. Its own process keeps the bench process small (a child inherits its parent's
peak memory on Linux) and the peer's libraries out of it."""

from __future__ import annotations

import importlib
import json
import resource
import sys
from pathlib import Path

from .manifest import load_manifest
from .stage import PeerInputs, UpstreamView


def stage_view(name: str, info: dict) -> UpstreamView:
    """An upstream view of a finished stage from a run report's entry (status, reason, dir)."""
    folder = Path(info["dir"]) if info.get("dir") else None
    record = json.loads((folder / "_record.json").read_text()) if folder is not None else {}
    return UpstreamView(name=name, status=info.get("status", "?"), reason=info.get("reason", ""), dir=folder,
                        artifacts=record.get("artifacts", {}), metrics=record.get("metrics", {}))


def run_peer(request: dict) -> dict:
    """Import and run `request["function"]` ("module:function") on the capture and stage outputs
    the request names; its metrics plus `peak_rss_mb` of this process."""
    module, _, func = request["function"].partition(":")
    function = getattr(importlib.import_module(module), func)
    capture = load_manifest(Path(request["capture"]))
    views = {name: stage_view(name, info) for name, info in request["stages"].items()}
    scratch = Path(request["scratch"])
    scratch.mkdir(parents=True, exist_ok=True)
    inputs = PeerInputs(capture=capture, own=views[request["stage"]],
                        upstream={k: v for k, v in views.items() if k != request["stage"]}, scratch=scratch)
    result = dict(function(inputs))
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return result


def main(argv: list[str]) -> int:
    request = json.loads(Path(argv[0]).read_text())
    if request.get("log"):  # library logs (COLMAP's glog) go to the file, not the bench's terminal
        import os

        fd = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        out = os.dup(1)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        try:
            result = run_peer(request)
        finally:
            os.dup2(out, 1)
    else:
        result = run_peer(request)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
