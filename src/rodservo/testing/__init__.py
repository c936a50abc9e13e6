"""Test doubles that speak real protocols (used by tests, CI and users).

`rodservo.testing.fake_ur` is a loopback fake UR controller (RTDE 30004, script 30003,
dashboard 29999) that the real ``ur_rtde`` wheel connects to, with fault injection and a
JSONL record of every command it received.
"""
