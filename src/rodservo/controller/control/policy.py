"""What a policy is: one `step(observation) -> command` per loop cycle, under the loop's safety net.

Everything that moves the arms — the shape servo, the Jacobian experiment's circle, the
data-collection walk, a user's own — is a `Policy` run by the one loop (`rodservo.loop.Loop`).
The loop reads the arms and the camera into an `Observation` (the `rodservo.observer.Observer`:
frame → centerline → features), asks the policy for a velocity command, limits it centrally and
sends it. The policy never talks to a device.

Holds. When an observation cannot be acted on (no fresh frame, an invalid or low-confidence
centerline, a shape outside the feature model's data) the loop *holds*: it sends zero and calls
``policy.hold(obs, reason)`` instead of ``step``, so a policy knows its command was not sent
(an exploration motion does not advance while the arms stand still). A hold longer than
`loop.hold_timeout_s` stops the run. `holds_on` says which kinds of hold stop a policy's
motion: the data-collection walk records an invalid centerline as a skipped sample and keeps
walking, but it holds on a stale camera like every other policy.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from rodservo.controller.control.estimators import JacobianEstimator

HOLD_CAMERA = "camera"  # no frame yet, or the newest frame is too old
HOLD_PERCEPTION = "perception"  # the centerline is not valid, or its confidence is too low
HOLD_FEATURES = "features"  # the shape is outside the feature model's training data
HOLD_KINDS = (HOLD_CAMERA, HOLD_PERCEPTION, HOLD_FEATURES)


@dataclass
class Observation:
    """One cycle's reading of the arms and the camera (base-frame poses, pixels)."""

    t: float  # cycle start on the loop's clock
    r: np.ndarray  # measured poses now, 3 per arm (what commands are limited against)
    c: np.ndarray | None = None  # centerline (N, 2) px; None when not usable (see `hold`)
    s: np.ndarray | None = None  # features (p,); None when not usable or not computed
    r_frame: np.ndarray | None = None  # the poses measured around the frame's capture time
    frame_t: float | None = None  # the frame's capture time
    frame_index: int | None = None
    new_frame: bool = False  # the first cycle that sees this frame
    hold: str = ""  # why the observation cannot be acted on ('' when it can)
    hold_kind: str = ""  # one of HOLD_KINDS when `hold` is set

    @property
    def r_seen(self) -> np.ndarray:
        """The poses that go with the centerline: measured at the frame's capture time."""
        return self.r if self.r_frame is None else self.r_frame


@dataclass
class Target:
    """The desired shape c̄* and its features s* = f(c̄*)."""

    c: np.ndarray
    s: np.ndarray
    pose: np.ndarray | None = None  # the pose it was recorded at, when known


@dataclass
class StepInfo:
    """What a policy did this cycle (for the run log and the status)."""

    phase: str
    e_norm: float = float("nan")
    t3: float = float("nan")
    cond: float = float("nan")
    updated: bool = False
    skip_reason: str = ""
    note: str = ""
    hold: str = ""  # the policy itself holds this cycle (zero sent, the hold timeout runs): why
    extra: dict = field(default_factory=dict)


class Policy:
    """Base class of everything the loop runs (see module docstring)."""

    name: str = "policy"
    holds_on: frozenset = frozenset(HOLD_KINDS)
    needs_features: bool = True  # False: the observer stops at the centerline (no feature model)
    # the loop's start check (rodservo.drivers.base.start_envelope) asks for the arms near start_pose;
    # False only for the way back there (`rodservo.controller.control.homing.ReturnToStart`)
    needs_start_pose: bool = True
    estimator: JacobianEstimator | None = None  # the Jacobian estimator where the policy has one
    if TYPE_CHECKING:  # what the loop reads; a subclass gives them as attributes or (the servo) as properties
        @property
        def target(self) -> Target | None:  # the target shape (c̄*, s*) where the policy has one
            ...

        @property
        def t3(self) -> float:  # the shape error now, where the policy measures one
            ...

        @property
        def e_norm(self) -> float:
            ...
    else:
        target = None
        t3: float = float("nan")
        e_norm: float = float("nan")
    segment: int = 0  # which of the policy's targets it works on (a sequence of shapes)

    @property
    def phase(self) -> str:  # pragma: no cover - interface
        raise NotImplementedError

    def step(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:  # pragma: no cover - interface
        """The desired velocity (3 per arm, m/s and rad/s, before the central limits)."""
        raise NotImplementedError

    def hold(self, obs: Observation, reason: str) -> StepInfo:
        """The loop holds this cycle (zero sent): keep state, do not advance."""
        return StepInfo(self.phase, note="hold")

    def sent(self, command: np.ndarray, limited) -> None:
        """What the loop sent after the central limits (`limited`: their `LimitInfo`)."""

    @property
    def done(self) -> bool:
        """True when the policy has finished its work (the loop then stops the arms and ends)."""
        return False

    def outcome(self) -> tuple[str, str]:
        """(outcome, reason) once `done`: e.g. ('converged', 'T3 0.4 px'), ('completed', ...)."""
        return "completed", ""

    def time_limit_reason(self, seconds: float) -> str:
        return f"not finished within {seconds:g} s"

    def summary(self) -> dict:
        """Extra fields for the run's summary."""
        return {}
