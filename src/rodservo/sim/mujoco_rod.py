"""A rod or cable on a table, on MuJoCo: friction, gravity, inertia and (MuJoCo 4) plasticity.

The elastica (`rodservo.sim.rod`) is quasi-static and planar; this is its physical companion
for the `mujoco` robot driver (`rodservo.drivers.mujoco`). Pure computation: no clock, no I/O;
``mujoco`` is imported when a rod is built.

Model (built here as MJCF, so the same model runs on every MuJoCo version the extra allows)
------------------------------------------------------------------------------------------
* The rod: ``segments`` rigid capsules of length ds = L / n and diameter d (mass ρ·π d²/4·ds
  each), a chain from one gripper's fingers to the other's; at each of its n + 1 joints (the
  two clamps and between two capsules) three hinges: in-plane bending (axis z), out-of-plane
  bending (axis y), twist (axis x). The discrete Kirchhoff rod: bending stiffness
  k_b = E I / ds, twist k_t = G J / ds with I = π d⁴ / 64, J = 2 I (E Young's modulus, G the
  shear modulus), twice that at the clamps (their half-length end elements). In the plane
  this is exactly the discrete elastica of `rodservo.sim.rod`: its energy (2), its nodes.
* Plasticity (MuJoCo ≥ 4: ``springyield``): ideal elasto-plastic bending. A joint bent by more
  than Δθ_y = 2 ε_y ds / d (the surface strain ε_y = ``yield_strain`` at curvature
  κ = Δθ / ds) moves its rest angle with it: the rod keeps the bend.
* Damping: each joint's viscous moment is ``damping_s`` × the elastic moment's rate
  (Kelvin-Voigt), integrated implicitly (``implicitfast``).
* Stiff springs and a small time step: the joints' explicit springs ring at
  ω = sqrt(k / I_joint), kHz for a stiff rod's physical segment inertia. Each joint gets the
  armature that brings ω to ``OMEGA_DT`` / dt (stable at the time step); the rod's bending
  modes then ring at ≈ 15 Hz at dt = 1/480 s instead. Gravity, friction and every static
  equilibrium are unchanged; the rod follows a gripper moving at 1 cm/s within a few ms.
* The table: a box whose top is z = 0, friction μ against the rod (the table geom's priority
  makes its friction the contact's; elliptic cones); the rod rests on it at z = d/2 under
  gravity (9.81 m/s²).
* The grippers: two mocap bodies at z = d/2, each with its x axis along its heading φ (the
  direction in which the rod leaves it, the `rodservo.sim.world` convention), the targets of
  the arms' poses. Each holds fingers (``FINGER_MASS``, their weight compensated) welded to
  it, and the fingers clamp the rod's end: the first joint's frame, and one at the last
  capsule's end turned by π (the rod *enters* the second gripper), so the end tangents are
  set by the grippers' yaw. (A weld straight onto a light capsule is a soft constraint
  scaled by the capsule's inertia: it let a stiff rod's ends turn by 0.9 rad; the fingers'
  inertia makes it hold to 0.02 mm and 1 mrad.)

Faults (`MujocoRod.fault`): a non-finite state or a MuJoCo warning (the simulation is
unstable), a rod point that rises more than ``lift_tolerance_m`` above its resting height or
lies outside the table (the rod left the table), and an end farther than
``slip_tolerance_m`` / ``slip_tolerance_rad`` from its gripper (it slipped). The driver
turns each into an arm fault; nothing here resets the rod.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81
FINGER_MASS = 2.0  # each gripper's fingers [kg] (weight compensated): module docstring
FINGER_INERTIA = 0.01  # [kg m²]
OMEGA_DT = 0.2  # the joints' spring frequency × the time step (armature): stable for an explicit spring

# The presets: `robot.mujoco.preset`; every rod key the config leaves null takes the preset's value.
PRESETS: dict[str, dict] = {
    # the paper's: a carbon-fibre rod (friction/bending μmg/(EI/L²) ≈ 0.02 at μ 0.3, L 0.5 m)
    "stiff_rod": {"diameter": 0.004, "youngs_modulus": 2.0e10, "shear_modulus": 8.0e9, "density": 1600.0,
                  "friction": 0.3, "damping_s": 0.02, "yield_strain": None},
    # a soft electric cable: copper strands in PVC (friction/bending ≈ 7.6 at μ 0.5)
    "soft_cable": {"diameter": 0.006, "youngs_modulus": 5.0e7, "shear_modulus": 1.7e7, "density": 1400.0,
                   "friction": 0.5, "damping_s": 0.02, "yield_strain": None},
    # a rubber hose, 10 mm (friction/bending ≈ 20 at μ 0.5)
    "rubber_hose": {"diameter": 0.010, "youngs_modulus": 5.0e6, "shear_modulus": 1.7e6, "density": 1100.0,
                    "friction": 0.5, "damping_s": 0.02, "yield_strain": None},
}


@dataclass(frozen=True)
class RodMaterial:
    """The rod's physics (SI units). `friction_ratio` says whether friction or bending rules."""

    length: float
    diameter: float
    youngs_modulus: float
    shear_modulus: float
    density: float
    friction: float
    damping_s: float
    yield_strain: float | None
    segments: int
    timestep: float

    @property
    def ds(self) -> float:
        return self.length / self.segments

    @property
    def area(self) -> float:
        return math.pi * self.diameter ** 2 / 4.0

    @property
    def second_moment(self) -> float:
        return math.pi * self.diameter ** 4 / 64.0

    @property
    def bending_stiffness(self) -> float:
        """E I [N m²]."""
        return self.youngs_modulus * self.second_moment

    @property
    def weight(self) -> float:
        """m g of the whole rod [N]."""
        return self.density * self.area * self.length * GRAVITY

    @property
    def friction_ratio(self) -> float:
        """μ m g / (E I / L²): the table's friction force against the bending force scale (≫ 1: a
        cable whose shape friction decides; ≪ 1: a rod the elastica describes)."""
        return self.friction * self.weight / (self.bending_stiffness / self.length ** 2)

    @property
    def yield_angle(self) -> float | None:
        """Δθ_y = 2 ε_y ds / d: the joint bend beyond which it stays bent [rad]."""
        return None if self.yield_strain is None else 2.0 * self.yield_strain * self.ds / self.diameter


def resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """`n` points equally spaced by arc length along the polyline `points` (K, 2)."""
    p = np.asarray(points, dtype=float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


def _quat_z(phi: float) -> np.ndarray:
    return np.array([math.cos(phi / 2.0), 0.0, 0.0, math.sin(phi / 2.0)])


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rod_xml(mat: RodMaterial, table_size: tuple[float, float], table_center: tuple[float, float] = (0.0, 0.0),
            plastic: bool = False, cone: str = "elliptic") -> str:
    """The MJCF of the scene (module docstring); the chain straight along x (its rest shape)."""
    n, ds, r = mat.segments, mat.ds, mat.diameter / 2.0
    kb = mat.bending_stiffness / ds
    kt = mat.shear_modulus * 2.0 * mat.second_moment / ds
    dt = mat.timestep
    seg_mass = mat.density * mat.area * ds
    # armature: ω = sqrt(k / (I + a)) ≤ OMEGA_DT / dt (module docstring)
    i_phys = seg_mass * ds ** 2 / 3.0
    arm_b = max(0.0, kb * (dt / OMEGA_DT) ** 2 - i_phys)
    arm_t = max(0.0, kt * (dt / OMEGA_DT) ** 2 - seg_mass * r ** 2 / 2.0)
    yb = f' springyield="{mat.yield_angle:.9g}"' if plastic and mat.yield_angle is not None else ""
    mu = mat.friction
    tx, ty = table_size
    cx, cy = table_center

    def joints(i: int, f: float = 1.0) -> str:
        """The three hinges of joint i; `f`: the stiffness factor (2 at a clamp: a half-length element)."""
        b, t = f * kb, f * kt
        yf = f' springyield="{mat.yield_angle / f:.9g}"' if yb and mat.yield_angle is not None else ""
        return (f'<joint name="bz{i}" type="hinge" axis="0 0 1" stiffness="{b:.9g}" damping="{b * mat.damping_s:.9g}" '
                f'armature="{f * arm_b:.9g}"{yf}/>'
                f'<joint name="by{i}" type="hinge" axis="0 1 0" stiffness="{b:.9g}" damping="{b * mat.damping_s:.9g}" '
                f'armature="{f * arm_b:.9g}"{yf}/>'
                f'<joint name="tx{i}" type="hinge" axis="1 0 0" stiffness="{t:.9g}" damping="{t * mat.damping_s:.9g}" '
                f'armature="{f * arm_t:.9g}"/>')

    geom = (f'<geom type="capsule" fromto="0 0 0 {ds:.9g} 0 0" size="{r:.9g}" mass="{seg_mass:.9g}" '
            f'contype="1" conaffinity="0" condim="3" friction="{mu:.6g} 0.005 0.0001"/>')
    fm, fi = FINGER_MASS, FINGER_INERTIA
    finger = (f'<inertial pos="0 0 0" mass="{fm:.9g}" diaginertia="{fi:.9g} {fi:.9g} {fi:.9g}"/>')
    body = f'<body name="tip" pos="{ds:.9g} 0 0" quat="0 0 0 1" gravcomp="1">{joints(n, 2.0)}{finger}</body>'
    for i in range(n - 1, 0, -1):
        body = f'<body name="s{i}" pos="{ds:.9g} 0 0">{joints(i)}{geom}{body}</body>'
    chain = (f'<body name="f0" pos="0 0 {r:.9g}" gravcomp="1"><freejoint name="root"/>{finger}'
             f'<body name="s0">{joints(0, 2.0)}{geom}{body}</body></body>')
    return f"""<mujoco model="rodservo-rod">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt:.9g}" gravity="0 0 {-GRAVITY}" integrator="implicitfast" cone="{cone}"/>
  <worldbody>
    <geom name="table" type="box" pos="{cx:.9g} {cy:.9g} -0.01" size="{tx / 2:.9g} {ty / 2:.9g} 0.01"
          contype="0" conaffinity="1" condim="3" priority="1" friction="{mu:.6g} 0.005 0.0001"/>
    <body name="grip0" mocap="true" pos="0 0 {r:.9g}"/>
    <body name="grip1" mocap="true" pos="{mat.length:.9g} 0 {r:.9g}" quat="0 0 0 1"/>
    {chain}
  </worldbody>
  <equality>
    <weld name="clamp0" body1="f0" body2="grip0" relpose="0 0 0 1 0 0 0" solref="{2 * dt:.9g} 1"/>
    <weld name="clamp1" body1="tip" body2="grip1" relpose="0 0 0 1 0 0 0" solref="{2 * dt:.9g} 1"/>
  </equality>
</mujoco>"""


class MujocoRod:
    """The rod on the table between two grippers, advanced by MuJoCo (module docstring).

    `points0` is the rod's initial shape in the table frame (K, 2), left → right (resampled to
    the chain's nodes; e.g. the elastica's equilibrium at the start pose); `grippers` the two
    table-frame poses (x, y, φ). The rod is put there at rest and settled for `settle_s`."""

    def __init__(self, mat: RodMaterial, points0: np.ndarray, grippers, *, table_size=(1.6, 1.0),
                 table_center=(0.0, 0.0), lift_tolerance_m: float = 0.01, slip_tolerance_m: float = 0.003,
                 slip_tolerance_rad: float = 0.1, settle_s: float = 0.25):
        import mujoco

        self.mujoco = mujoco
        self.mat = mat
        self.version = mujoco.__version__
        self.plastic = mat.yield_strain is not None
        if self.plastic and not hasattr(mujoco.MjModel, "jnt_springyield"):
            from rodservo.errors import ConfigError

            raise ConfigError(f"robot.mujoco.yield_strain: plasticity needs MuJoCo 4 (springyield); this is MuJoCo "
                              f"{self.version}; set it null for an elastic rod")
        self.table_size = (float(table_size[0]), float(table_size[1]))
        self.table_center = (float(table_center[0]), float(table_center[1]))
        self.lift_tolerance_m = float(lift_tolerance_m)
        self.slip_tolerance_m = float(slip_tolerance_m)
        self.slip_tolerance_rad = float(slip_tolerance_rad)
        self.model = mujoco.MjModel.from_xml_string(rod_xml(mat, self.table_size, self.table_center, self.plastic))
        self.data = mujoco.MjData(self.model)
        n = mat.segments
        self._seg_ids = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"s{i}") for i in range(n)]
        self._tip_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "tip")
        self._finger_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, "f0")
        self._grip_body = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"grip{i}") for i in range(2)]
        self._mocap = [int(self.model.body_mocapid[b]) for b in self._grip_body]
        self._bz = [int(self.model.jnt_qposadr[mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, f"bz{i}")])
                    for i in range(n + 1)]
        self.steps = 0
        self._fault = ""
        self.place(points0, grippers)
        self.set_grippers(grippers)
        mujoco.mj_forward(self.model, self.data)  # the grippers' frames there (the fault checks read them)
        self.step(max(0, int(round(settle_s / mat.timestep))))
        self.steps = 0

    # -- state ------------------------------------------------------------------------------
    def place(self, points0: np.ndarray, grippers) -> None:
        """The rod at rest along `points0` (resampled to its nodes), on the table."""
        mujoco = self.mujoco
        n, r = self.mat.segments, self.mat.diameter / 2.0
        p = resample_polyline(points0, n + 1)
        heading = np.arctan2(np.diff(p[:, 1]), np.diff(p[:, 0]))
        mujoco.mj_resetData(self.model, self.data)
        q = self.data.qpos
        (x0, y0, phi0), (_, _, phi1) = grippers
        q[0:3] = [x0, y0, r]
        q[3:7] = _quat_z(float(phi0))
        # joint 0 at the clamp, 1..n-1 between the capsules, n at the far clamp (the rod enters it: φ1 + π)
        rel = _wrap(np.diff(np.concatenate([[phi0], heading, [phi1 + np.pi]])))
        for adr, a in zip(self._bz, rel, strict=True):
            q[adr] = a
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def set_grippers(self, grippers) -> None:
        """The two grippers' table-frame poses (x, y, φ): the mocap bodies there."""
        r = self.mat.diameter / 2.0
        for k, (x, y, phi) in enumerate(grippers):
            m = self._mocap[k]
            self.data.mocap_pos[m] = (x, y, r)
            self.data.mocap_quat[m] = _quat_z(float(phi))

    def step(self, n: int = 1) -> None:
        """`n` engine steps of `timestep` each; a fault stops stepping (it is checked per step)."""
        mujoco = self.mujoco
        for _ in range(int(n)):
            if self._fault:
                return
            mujoco.mj_step(self.model, self.data)
            self.steps += 1
            self._fault = self._unstable()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def nodes3(self) -> np.ndarray:
        """The chain's n + 1 nodes (x, y, z), left → right."""
        xpos = self.data.xpos
        pts = xpos[self._seg_ids]
        return np.vstack([pts, xpos[self._tip_id]])

    def points(self) -> np.ndarray:
        """The rod's nodes in the table plane (n + 1, 2), left → right."""
        return self.nodes3()[:, :2].copy()

    # -- faults -----------------------------------------------------------------------------
    def _unstable(self) -> str:
        d = self.data
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            return f"MuJoCo simulation unstable: non-finite state at t = {d.time:.3f} s"
        for w in (self.mujoco.mjtWarning.mjWARN_BADQACC, self.mujoco.mjtWarning.mjWARN_BADQPOS,
                  self.mujoco.mjtWarning.mjWARN_BADQVEL):
            if d.warning[w].number > 0:
                return f"MuJoCo simulation unstable: {w.name} at t = {d.time:.3f} s (time step too large for the rod?)"
        return ""

    def fault(self) -> str:
        """'' while the rod is sound, else why not (module docstring): unstable, off the table, slipped."""
        if self._fault:
            return self._fault
        nodes = self.nodes3()
        r = self.mat.diameter / 2.0
        lift = float(np.max(nodes[:, 2]) - r)
        if lift > self.lift_tolerance_m:
            i = int(np.argmax(nodes[:, 2]))
            return (f"the rod left the table: node {i} is {1000 * lift:.1f} mm above it (allowed "
                    f"{1000 * self.lift_tolerance_m:g} mm)")
        cx, cy = self.table_center
        hx, hy = self.table_size[0] / 2.0, self.table_size[1] / 2.0
        off = (np.abs(nodes[:, 0] - cx) > hx) | (np.abs(nodes[:, 1] - cy) > hy)
        if np.any(off):
            return f"the rod left the table: node {int(np.argmax(off))} is past the table's edge"
        for k, (dist, ang) in enumerate(self.clamp_errors()):
            if dist > self.slip_tolerance_m or ang > self.slip_tolerance_rad:
                return (f"the rod's {'first' if k == 0 else 'second'} end slipped from its gripper: "
                        f"{1000 * dist:.1f} mm, {ang:.3f} rad off (allowed {1000 * self.slip_tolerance_m:g} mm, "
                        f"{self.slip_tolerance_rad:g} rad)")
        return ""

    def clamp_errors(self) -> list[tuple[float, float]]:
        """Each end's distance [m] and angle [rad] from its gripper's clamp frame."""
        d, out = self.data, []
        for body, grip in ((self._finger_id, self._grip_body[0]), (self._tip_id, self._grip_body[1])):
            dist = float(np.linalg.norm(d.xpos[body] - d.xpos[grip]))
            a = d.xmat[body].reshape(3, 3)
            b = d.xmat[grip].reshape(3, 3)
            c = (np.trace(a.T @ b) - 1.0) / 2.0
            out.append((dist, float(math.acos(max(-1.0, min(1.0, c))))))
        return out

    def plastic_angles(self) -> np.ndarray | None:
        """The in-plane joints' plastic rest angles [rad] (None: an elastic rod)."""
        if not self.plastic:
            return None
        return np.asarray(self.data.plastic, dtype=float).copy()
