"""The loop's read step: the arms and the camera → one `Observation` (with its hold reason).

`Observer.observe(t)` does, in order (each stage timed):

1. ``robot``: read the arms (any unhealthy arm is a `Fault`: the run stops; so is a state that
   cannot be true, `rodservo.controller.control.state_check`: a clock that steps back or runs at
   another rate, a state too old, a pose that jumps further than any command can move it, an arm
   outside its workspace box); keep the measured poses in a short history; feed the simulated
   camera's `PoseTap` (HIL runs);
2. ``camera``: the newest frame; none yet, or older than `camera.max_frame_age_s` → a camera
   hold (no motion on a stale image);
3. ``centerline``: the simulator's truth, or the image pipeline; not valid, or its confidence
   below `perception.min_confidence` → a perception hold;
4. ``features``: s = f(c̄) (non-finite → `Fault`), and the decoder's out-of-training-data check
   (``reconstruction``): a shape the model cannot reconstruct → a features hold.

The observation also carries the poses measured around the frame's *capture* time
(`Observation.r_frame`: the two measured poses that bracket it, interpolated), which is what
the centerline goes with: a webcam's frame is 50-100 ms old when it arrives, and the arms have
moved since. A frame seen before (the camera has not delivered a new one since the last cycle)
is not processed again: its centerline and features are reused.
"""
from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

import numpy as np

from rodservo.controller.control.policy import HOLD_CAMERA, HOLD_FEATURES, HOLD_PERCEPTION, Observation
from rodservo.controller.control.servo import shape_error_px
from rodservo.controller.control.state_check import StateBounds, StateCheck
from rodservo.errors import Fault
from rodservo.geometry import PoseHistory

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config
    from rodservo.drivers.base import Camera, Frame, RobotDriver, RobotState

_perf = time.perf_counter


WRONG_PX = 3.0  # a valid centerline this far (mean, px) from the truth counts as confidently wrong


class Observer:
    """Arms + camera → `Observation` (see module docstring)."""

    def __init__(self, cfg: Config, robot: RobotDriver, camera: Camera, features=None, extractor=None,
                 pose_tap=None, history_s: float = 2.0):
        self.cfg = cfg
        self.robot, self.camera, self.features, self.extractor = robot, camera, features, extractor
        self.pose_tap = pose_tap
        self.truth = cfg.perception.source == "truth"
        self._history = PoseHistory(history_s)
        # what a measured state must be to be believed (the driver's look-ahead and tolerance set the box margin)
        self.state_check = StateCheck(StateBounds.from_config(cfg, getattr(robot, "limits", None),
                                                              getattr(robot, "tolerance", None)))
        self.last_state: RobotState | None = None
        self.last_frame: Frame | None = None
        self.last_centerline = None  # the image pipeline's last result (CenterlineResult)
        self.reconstruction_px = float("nan")
        self.frames = 0  # new frames processed
        self.frames_invalid = 0  # ... whose centerline was not valid (or not confident enough)
        # Simulated cameras give each frame's true centerline (Frame.truth): every centerline the
        # image pipeline judges valid and confident is checked against it — a confident, wrong
        # centerline is the worst outcome there is (the servo would act on it).
        self.frames_audited = 0  # valid, confident centerlines compared with the truth
        self.frames_valid_wrong = 0  # ... whose mean point-wise error exceeds WRONG_PX
        self.valid_error_max_px = 0.0  # the largest such mean error
        # ((frame index, timestamp), (c, s, hold, kind)) of the frame last processed
        self._perceived: tuple[tuple[int, float], tuple] | None = None
        floor = cfg.features.max_reconstruction_px
        self.reconstruction_limit = features.reconstruction_limit(floor) if features is not None else floor

    def audit(self, c: np.ndarray, truth) -> float:
        """Count a valid centerline against the true one: the mean point-wise distance [px]
        (the same order, first point at the right gripper, as the features see it)."""
        t = np.asarray(truth, dtype=float)
        err = shape_error_px(c, t) if t.shape == c.shape else float("inf")
        self.frames_audited += 1
        self.frames_valid_wrong += err > WRONG_PX
        self.valid_error_max_px = max(self.valid_error_max_px, err)
        return err

    def recheck_state(self) -> str:
        """A fresh read of the arms judged as `observe` judges it: the reason ('' when healthy and
        plausible). The loop asks it when the driver refused a command, to name the cause."""
        try:
            state = self.robot.read()
        except Exception:  # noqa: BLE001 - the refusal's own reason stands
            return ""
        if not state.healthy:
            return state.fault_reason
        return self.state_check.check(state)

    def pose_at(self, t: float) -> np.ndarray | None:
        """The measured poses at clock time `t`, interpolated between the two reads around it
        (the nearest read outside the history's span)."""
        return self._history.at(t)

    def observe(self, t0: float, stages: dict) -> Observation:
        ts = _perf()
        state = self.robot.read()
        stages["robot"] = _perf() - ts
        self.last_state = state
        if not state.healthy:
            raise Fault(state.fault_reason, "robot")
        implausible = self.state_check.check(state)
        if implausible:
            raise Fault(implausible, "robot")
        r = state.pose_vector
        self._history.add(t0, r)
        if self.pose_tap is not None:
            self.pose_tap.update(r)
        ts = _perf()
        frame = self.camera.read_latest()
        stages["camera"] = _perf() - ts
        self.last_frame = frame
        obs = Observation(t0, r)
        if frame is None:
            obs.hold, obs.hold_kind = "no camera frame yet", HOLD_CAMERA
            return obs
        obs.frame_t, obs.frame_index = frame.timestamp, frame.index
        obs.r_frame = self.pose_at(frame.timestamp)
        age = t0 - frame.timestamp
        key = (frame.index, frame.timestamp)
        last = self._perceived
        obs.new_frame = last is None or key != last[0]
        if age > self.cfg.camera.max_frame_age_s:
            obs.hold, obs.hold_kind = (f"camera frame too old ({age * 1000:.0f} ms > "
                                       f"{self.cfg.camera.max_frame_age_s * 1000:.0f} ms)"), HOLD_CAMERA
            return obs
        if last is None or key != last[0]:
            last = (key, self._perceive(frame, stages))
            self._perceived = last
            self.frames += 1
            self.frames_invalid += last[1][3] == HOLD_PERCEPTION
        obs.c, obs.s, obs.hold, obs.hold_kind = last[1]
        return obs

    def _perceive(self, frame, stages: dict) -> tuple:
        """(c, s, hold, kind) of a new frame."""
        ts = _perf()
        if self.truth:
            if frame.truth is None:
                raise Fault("perception.source is 'truth' but the camera gives no true centerline", "perception")
            c = np.asarray(frame.truth, dtype=float)
        else:
            res = self.extractor.extract(frame.image)
            self.last_centerline = res
            stages["centerline"] = _perf() - ts
            if not res.valid:
                return None, None, f"centerline not valid: {res.reason}", HOLD_PERCEPTION
            if res.confidence < self.cfg.perception.min_confidence:
                shown = math.floor(res.confidence * 1000) / 1000  # 0.8499 is 0.849, not "0.85 below 0.85"
                return None, None, (f"centerline confidence {shown:.3f} below "
                                    f"{self.cfg.perception.min_confidence:g} (rod partly hidden?)"), HOLD_PERCEPTION
            c = np.asarray(res.points, dtype=float)
        stages["centerline"] = _perf() - ts
        if not self.truth and frame.truth is not None:
            self.audit(c, frame.truth)
        if self.features is None:
            return c, None, "", ""
        ts = _perf()
        s = np.asarray(self.features.encode(c), dtype=float)
        stages["features"] = _perf() - ts
        if not np.all(np.isfinite(s)):
            raise Fault("features are not finite (NaN/inf from the feature model)", "features")
        ts = _perf()  # far outside the training data? (reconstruction error, mean px)
        self.reconstruction_px = shape_error_px(self.features.decode(s), c)
        stages["reconstruction"] = _perf() - ts
        if self.reconstruction_px > self.reconstruction_limit:
            return c, s, (f"shape outside the feature model's training data (reconstruction error "
                          f"{self.reconstruction_px:.1f} px > {self.reconstruction_limit:.1f} px): "
                          f"{self._model_advice()}"), HOLD_FEATURES
        return c, s, "", ""

    def _model_advice(self) -> str:
        """What to do when the rod in view is outside the model's data: a model for this rod made in simulation
        (a minute, no arm motion) where the model in use is not one already, else a collection."""
        from rodservo.models import RECOMMENDED_SAMPLES

        p = self.cfg.features.p
        meta = getattr(self.features, "meta", None) or {}
        collect = (f"rodservo collect --config <your config> --samples {RECOMMENDED_SAMPLES} --out data/<rod>, then "
                   f"rodservo train --data data/<rod> --config <your config> --out models/<rod>.pt")
        if meta.get("from_sim"):  # made in simulation for a rod: this one differs from what it was told
            return (f"the rod or the camera differs from what the simulated model was made for (rod.length, the "
                    f"rod's length in the image: 'rodservo snapshot --tune' measures it); make it again "
                    f"(rodservo train --from-sim --config <your config> --out models/<rod>_sim.pt, a minute, no arm "
                    f"motion) or train on a collection: {collect}; then set features.model to that file")
        return (f"the rod or the camera differs from the ones the model was trained on; make a model for this rod: "
                f"in a minute and with no arm motion, rodservo train --from-sim --config <your config> --out "
                f"models/<rod>_sim.pt (p = {p}), or from a collection on the arms: {collect}; then set "
                f"features.model to that file")
