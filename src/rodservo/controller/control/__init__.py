"""Jacobian estimation (eq. 9-13), the MPC command (eq. 15-19), the command limits and the servo."""
