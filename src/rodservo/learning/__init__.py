"""Data collection and feature-model training (`rodservo collect`, `rodservo train`)."""

# Default DAE input normalisation (see `rodservo.learning.train`): here, so the command lines can
# show it without importing the trainer at start-up.
DEFAULT_NORMALISATION = "whiten"
DEFAULT_WHITEN_FLOOR_PX = 20.0
