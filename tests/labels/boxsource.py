"""A model-free label source for builder tests (importable by a killed child process)."""

import os
import signal

import numpy as np

from clipfields.labels import LabelInstance, LabelSource


class BoxSource(LabelSource):
    """'box' where depth < 1.5 m, 'wall' elsewhere; optionally dies at one frame."""

    name = "test-boxes"

    def __init__(self, fail_at=None, kill_at=None):
        super().__init__()
        self.fail_at, self.kill_at = fail_at, kill_at

    def __call__(self, frame):
        if frame.index == self.fail_at:
            raise RuntimeError("simulated crash")
        if frame.index == self.kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        d = frame.depth
        conf = np.full(d.shape, 0.75, np.float32)
        return [
            LabelInstance("box", mask=(d > 0) & (d < 1.5), confidence=conf, instance_id=1),
            LabelInstance("wall", mask=d >= 1.5, confidence=0.5),
        ]
