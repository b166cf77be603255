"""Toy stages that fail for chosen captures only (by manifest name), to show that one capture's
failure stays its own: a stage blaming its input, and a stage that kills the process running it
(under Ray, the worker), which only a crashed worker looks like."""

from __future__ import annotations

import os
import signal
from typing import ClassVar

from pipeline.errors import StageInputError
from pipeline.registry import Registry
from tests.pipeline.toy_stages import (
    PRESETS,
    ToyCalibrate,
    ToyEvaluate,
    ToyIngest,
    ToyMesh,
)


class FaultyIngest(ToyIngest):
    def run(self, ctx):
        if "corrupt" in ctx.capture.manifest.name:
            raise StageInputError(f"{ctx.capture.manifest.shots[0].file}: truncated PNG; re-export the file")
        return super().run(ctx)


class WorkerKillingMesh(ToyMesh):
    def run(self, ctx):
        if "kill-worker" in ctx.capture.manifest.name:
            os.kill(os.getppid(), signal.SIGKILL)  # the process that runs this stage's child
            signal.pause()
        return super().run(ctx)


def fault_registry() -> Registry:
    return Registry.of([FaultyIngest(), ToyCalibrate(), WorkerKillingMesh(), ToyEvaluate()], presets_dir=PRESETS)


class GreedyEvaluate(ToyEvaluate):
    """Declares more than a small machine has: a GPU and many CPUs (the Ray executor must still place it)."""

    resources: ClassVar[dict[str, float]] = {"cpu": 64, "gpu": 1}


def greedy_registry() -> Registry:
    return Registry.of([FaultyIngest(), ToyCalibrate(), WorkerKillingMesh(), GreedyEvaluate()], presets_dir=PRESETS)
