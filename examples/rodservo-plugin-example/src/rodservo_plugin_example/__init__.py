"""A worked example of a rodservo plug-in (README.md): a robot driver and a camera."""
