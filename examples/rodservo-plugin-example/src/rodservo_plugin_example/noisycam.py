"""`NoisySimCamera`: rodservo's simulated camera with extra Gaussian pixel noise.

A camera is a `rodservo.drivers.base.Camera` subclass; this one extends the simulated camera, so it
draws whatever the robot driver's simulator gives it and declares what it is like the `sim` camera
(``simulated``: images like the packaged models'; ``ground_truth``: frames carry the true centerline).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from rodservo.config.fields import setting
from rodservo.drivers.camera_sim import SimCamera


@dataclass
class NoisySimConfig:
    """The simulated camera with extra pixel noise (camera `noisysim`, from rodservo-plugin-example)."""

    sigma: float = setting(1.0, min=0.0, max=50.0, doc="std of the added pixel noise [grey levels]")


class NoisySimCamera(SimCamera):
    name = "noisysim"
    config_cls = NoisySimConfig  # the block `camera.noisysim`; the rendering itself is `camera.sim`'s
    simulated = True
    ground_truth = True

    def __init__(self, cfg, *args, **kw):
        super().__init__(cfg, *args, **kw)
        self.sigma = float(cfg.camera.noisysim.sigma)
        self._noise_rng = np.random.default_rng(7)
        self._noisy: dict[int, object] = {}

    def read_latest(self):
        frame = super().read_latest()
        if frame is None or frame.image is None or self.sigma <= 0:
            return frame
        if frame.index not in self._noisy:  # the same frame object again until a new one is delivered
            img = frame.image.astype(np.float32) + self._noise_rng.normal(0.0, self.sigma, frame.image.shape)
            self._noisy = {frame.index: dataclasses.replace(frame, image=np.clip(img, 0, 255).astype(np.uint8))}
        return self._noisy[frame.index]
