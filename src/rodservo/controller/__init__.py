"""The numerical core of the loop, in the order of the loop's diagram (docs/loop.md):

* `perception` — camera frame → rod mask → SOM centerline c̄ (paper III-B, V-A);
* `features` — s = f(c̄): the DAE (the paper's method) and PCA (its baseline) (III-A);
* `control` — Broyden Jacobian estimators (eq. 9-13), MPC (eq. 15-19), the command limits
  (saturation, workspace, gripper distance) and the shape servo's phases.

Pure and I/O-free: nothing here imports the drivers, the learning code, the command line, or
does file, socket or thread work (tests/test_layering.py checks it).
"""
