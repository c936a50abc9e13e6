"""`rodservo bench sim`: accuracy and step time of the elastic-rod simulator.

1. Accuracy: both ends clamped at angle 0, chord d. The simulated midpoint height is
   compared with the closed-form clamped-clamped elastica ``h/L = k/K(k)``,
   ``d/L = 2E(k)/K(k) - 1`` (:func:`rodservo.sim.rod.clamped_elastica_midheight`).
2. Step time: one quasi-static ``ElasticRod.solve`` per 30 Hz control step while both
   ends move smoothly at about 0.01 m/s and 0.1 rad/s (random sums of sinusoids), rod
   0.5 m, ends about 0.4 m apart, end angles within +-0.35 rad. Median and p99 over
   the run.
3. Baseline (if scipy is importable): the authors' simulator, the tangent angle as a
   short Fourier series ``theta(s) = a0 + a1 s + sum_{i=1}^{4} b_i sin(2 pi i s/L) +
   c_i cos(2 pi i s/L)`` whose bending energy ``int theta'^2 ds`` is minimised by
   ``scipy.optimize.minimize(method='SLSQP')`` under the end-position (100-point sum)
   and end-angle constraints, warm-started from the previous step, on the same motion.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from rodservo.sim.rod import ElasticRod, clamped_elastica_midheight

ACCURACY_RATIOS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--segments", type=int, default=100, help="rod segments (default 100)")
    parser.add_argument("--length", type=float, default=0.5, help="rod length [m] (default 0.5)")
    parser.add_argument("--steps", type=int, default=3000,
                        help="30 Hz steps of continuous motion to time (default 3000 = 100 s)")
    parser.add_argument("--baseline-steps", type=int, default=60,
                        help="steps timed for the Fourier+SLSQP baseline (default 60; 0 = skip)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random motion")


# --------------------------------------------------------------------------------------------
# motion
# --------------------------------------------------------------------------------------------

def smooth_motion(n_steps: int, length: float = 0.5, rate_hz: float = 30.0, speed: float = 0.01,
                  angular_speed: float = 0.1, gap: float = 0.4, max_angle: float = 0.35,
                  seed: int = 0) -> np.ndarray:
    """End poses ``(n_steps, 2, 3)`` of a smooth random motion of both grippers.

    Each coordinate of each end is a sum of three sinusoids with random phases and
    frequencies (0.05-0.2 Hz); the position amplitudes are set so that each end's RMS
    speed is ``speed`` [m/s], the angle amplitudes give RMS rate ``angular_speed`` and
    keep ``|phi| <= max_angle``. Ends sit ``gap`` apart on the x axis at rest, scaled to
    the rod: ``gap`` is for a 0.5 m rod.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n_steps) / rate_hz
    scale = length / 0.5
    out = np.zeros((n_steps, 2, 3))
    centers = np.array([[-gap / 2 * scale, 0.0], [gap / 2 * scale, 0.0]])
    for end in range(2):
        vel = np.zeros((n_steps, 2))
        for axis in range(2):
            w = 2 * np.pi * rng.uniform(0.05, 0.2, 3)
            ph = rng.uniform(0, 2 * np.pi, 3)
            amp = rng.uniform(0.5, 1.0, 3) / w
            out[:, end, axis] = (amp * np.sin(np.outer(t, w) + ph)).sum(axis=1)
            vel[:, axis] = (amp * w * np.cos(np.outer(t, w) + ph)).sum(axis=1)
        rms = math.sqrt(float(np.mean(np.sum(vel ** 2, axis=1))))
        out[:, end, :2] *= speed / rms
        out[:, end, :2] += centers[end]
        w = 2 * np.pi * rng.uniform(0.05, 0.2, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        amp = rng.uniform(0.5, 1.0, 3) / w
        ang = (amp * np.sin(np.outer(t, w) + ph)).sum(axis=1)
        rate = (amp * w * np.cos(np.outer(t, w) + ph)).sum(axis=1)
        ang *= angular_speed / math.sqrt(float(np.mean(rate ** 2)))
        peak = float(np.abs(ang).max())
        if peak > max_angle:
            ang *= max_angle / peak
        out[:, end, 2] = ang
    return out


# --------------------------------------------------------------------------------------------
# the authors' approach (baseline)
# --------------------------------------------------------------------------------------------

class FourierSLSQPRod:
    """The authors' simulator, re-implemented: Fourier tangent angle + SLSQP per step.

    ``theta(s) = a0 + a1 s + sum_{i=1}^{m} (b_i sin(2 pi i s/L) + c_i cos(2 pi i s/L))``,
    m = 4 (10 parameters). Energy ``int_0^L theta'^2 ds = a1^2 L + sum (2 pi i/L)^2 L/2
    (b_i^2 + c_i^2)`` (closed form); equality constraints: the end position as the
    sum of ``N = 100`` samples ``L/N (cos theta_k, sin theta_k)`` and both end angles.
    SLSQP with finite-difference gradients, as in the authors' code, warm-started.
    """

    def __init__(self, length: float, harmonics: int = 4, samples: int = 100):
        from scipy.optimize import minimize  # noqa: F401  (import check)
        self.L = float(length)
        self.m = harmonics
        self.N = samples
        s = (np.arange(samples) + 0.5) / samples * self.L
        i = np.arange(1, harmonics + 1)
        # basis matrix: theta_k = B @ a
        self.B = np.hstack([np.ones((samples, 1)), s[:, None],
                            np.sin(2 * np.pi * np.outer(s, i) / self.L),
                            np.cos(2 * np.pi * np.outer(s, i) / self.L)])
        self.b0 = np.concatenate([[1.0, 0.0], np.zeros(harmonics), np.ones(harmonics)])        # theta(0)
        self.b1 = np.concatenate([[1.0, self.L], np.zeros(harmonics), np.ones(harmonics)])     # theta(L)
        self.wE = np.concatenate([[0.0, self.L], (2 * np.pi * i / self.L) ** 2 * self.L / 2,
                                  (2 * np.pi * i / self.L) ** 2 * self.L / 2])
        self.a: np.ndarray | None = None

    def solve(self, start, end, buckle: float = 1.0) -> np.ndarray:
        from scipy.optimize import minimize
        x0, y0, p0 = start
        x1, y1, p1 = end
        dx, dy = x1 - x0, y1 - y0
        ds = self.L / self.N
        B, b0, b1, wE = self.B, self.b0, self.b1, self.wE

        def energy(a):
            return float(wE @ (a * a))

        def cons(a):
            th = B @ a
            return np.array([ds * np.cos(th).sum() - dx, ds * np.sin(th).sum() - dy,
                             b0 @ a - p0, b1 @ a - p1])

        if self.a is None:
            a = np.zeros(2 + 2 * self.m)
            a[0] = p0
            a[2] = 0.5 * buckle          # first sine harmonic: bend to one side
        else:
            a = self.a
        res = minimize(energy, a, method="SLSQP", constraints=[{"type": "eq", "fun": cons}],
                       options={"maxiter": 200, "ftol": 1e-10})
        self.a = res.x
        th = B @ res.x
        pts = np.empty((self.N + 1, 2))
        pts[0] = (x0, y0)
        pts[1:, 0] = x0 + ds * np.cumsum(np.cos(th))
        pts[1:, 1] = y0 + ds * np.cumsum(np.sin(th))
        return pts


# --------------------------------------------------------------------------------------------

def _percentile(x, q):
    return float(np.percentile(np.asarray(x), q))


def run(args) -> int:
    L = float(args.length)
    n = int(args.segments)
    try:
        import scipy.optimize  # noqa: F401
        have_scipy = True
    except ImportError:
        have_scipy = False

    # 1. accuracy ------------------------------------------------------------------------
    print(f"Elastic rod simulator: L = {L:g} m, {n} segments\n")
    print("Accuracy: both ends clamped at angle 0, midpoint height vs the closed-form elastica")
    head = f"{'d/L':>6} {'h/L sim':>10} {'h/L exact':>10} {'error % of L':>13} {'iters':>6} {'stable':>7}"
    if have_scipy:
        head += f" {'Fourier h/L':>12} {'its err %L':>11}"
    print(head)
    worst = 0.0
    for r in ACCURACY_RATIOS:
        rod = ElasticRod(length=L, n_segments=n, buckle="up")
        shape = rod.solve((0.0, 0.0, 0.0), (r * L, 0.0, 0.0))
        h = float(shape.point_at(L / 2)[1]) / L
        h_exact = clamped_elastica_midheight(r)
        err = abs(h - h_exact) * 100.0
        worst = max(worst, err)
        line = f"{r:6.2f} {h:10.6f} {h_exact:10.6f} {err:13.5f} {shape.iterations:6d} {str(shape.stable):>7}"
        if have_scipy:
            fs = FourierSLSQPRod(L)
            pts = fs.solve((0.0, 0.0, 0.0), (r * L, 0.0, 0.0))
            hf = float(np.interp(L / 2, np.linspace(0, L, len(pts)), pts[:, 1])) / L
            line += f" {hf:12.6f} {abs(hf - h_exact) * 100:11.4f}"
        print(line)
    print(f"max error: {worst:.5f} % of L (target 0.05 %)\n")

    # 2. step time during continuous motion --------------------------------------------------
    steps = max(2, int(args.steps))
    motion = smooth_motion(steps, length=L, seed=args.seed)
    rod = ElasticRod(length=L, n_segments=n, buckle="up")
    rod.solve(tuple(motion[0, 0]), tuple(motion[0, 1]))          # cold start, not timed
    times = np.empty(steps - 1)
    iters = np.empty(steps - 1, dtype=int)
    methods: dict[str, int] = {}
    unstable = 0
    clock = time.perf_counter
    for k in range(1, steps):
        s, e = tuple(motion[k, 0]), tuple(motion[k, 1])
        t0 = clock()
        shape = rod.solve(s, e)
        times[k - 1] = clock() - t0
        iters[k - 1] = shape.iterations
        methods[shape.method] = methods.get(shape.method, 0) + 1
        unstable += not shape.stable
    d = np.linalg.norm(motion[:, 1, :2] - motion[:, 0, :2], axis=1)
    v = np.linalg.norm(np.diff(motion[:, :, :2], axis=0), axis=2) * 30.0
    w = np.abs(np.diff(motion[:, :, 2], axis=0)) * 30.0
    print(f"Step time: {steps - 1} quasi-static solves at 30 Hz, end distance "
          f"{d.min():.3f}-{d.max():.3f} m, speed RMS {math.sqrt(np.mean(v ** 2)):.4f} m/s, "
          f"rate RMS {math.sqrt(np.mean(w ** 2)):.3f} rad/s, |phi| <= {np.abs(motion[:, :, 2]).max():.2f} rad")
    med = float(np.median(times))
    print(f"{'solver':<28} {'median ms':>10} {'p99 ms':>9} {'max ms':>9} {'iters (mean)':>13}")
    print(f"{'elastica Newton (this)':<28} {med * 1e3:10.3f} {_percentile(times, 99) * 1e3:9.3f} "
          f"{times.max() * 1e3:9.3f} {iters.mean():13.2f}")
    print("  paths: " + ", ".join(f"{k} {v}" for k, v in sorted(methods.items()))
          + f"; unstable results: {unstable}; target median <= 1 ms: "
          + ("met" if med <= 1e-3 else "NOT met"))

    # 3. baseline ------------------------------------------------------------------------
    nb = min(int(args.baseline_steps), steps - 1)
    if nb <= 0:
        print("baseline: skipped (--baseline-steps 0)")
    elif not have_scipy:
        print("baseline (Fourier series + scipy SLSQP): skipped, scipy is not importable here")
    else:
        fs = FourierSLSQPRod(L)
        fs.solve(tuple(motion[0, 0]), tuple(motion[0, 1]))
        bt = np.empty(nb)
        for k in range(1, nb + 1):
            t0 = clock()
            fs.solve(tuple(motion[k, 0]), tuple(motion[k, 1]))
            bt[k - 1] = clock() - t0
        bmed = float(np.median(bt))
        print(f"{'Fourier+SLSQP (authors)':<28} {bmed * 1e3:10.3f} {_percentile(bt, 99) * 1e3:9.3f} "
              f"{bt.max() * 1e3:9.3f} {'-':>13}   ({nb} steps)")
        print(f"speed ratio (median): {bmed / med:.0f}x faster")
    return 0
