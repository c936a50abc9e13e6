"""rodservo: visual shape servoing of elastic rods (DAE features, Broyden Jacobian, MPC)."""
__version__ = "0.1.0"
