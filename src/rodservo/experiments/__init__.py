"""The paper's evaluations, run in the simulator (`rodservo experiment NAME`).

* ``jacobian``: Jacobian validation along a circular motion (paper Sec. IV-B / V-C,
  Fig. 7-8 and 15-16): T1 and T2 (eq. 23-24) of R1, SR1, DFP and BFGS updated side by side
  from the same measurements. See `rodservo.experiments.jacobian`.
"""

EXPERIMENTS = {
    "jacobian": "Jacobian validation on a circle: T1/T2 of r1, sr1, dfp, bfgs side by side (Fig. 7-8, 15-16)",
}
