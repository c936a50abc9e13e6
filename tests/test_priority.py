"""`loop.nice` (rodservo.loop.raise_priority): a run in real time raises its priority; one on a simulated
clock (a dry run with --sim-time, a simulated collection) keeps the PC's, having no deadline to keep."""
import os
import subprocess
import sys


def _nice_after(clock_expr: str) -> int:
    code = ("import os\nfrom rodservo.clock import RealClock, SimClock\nfrom rodservo.loop import raise_priority\n"
            f"why = raise_priority(-5, {clock_expr})\nprint(os.getpriority(os.PRIO_PROCESS, 0), repr(why))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return int(p.stdout.split()[0])


def test_a_simulated_clock_keeps_the_priority_a_real_one_raises_it_where_allowed():
    base = os.getpriority(os.PRIO_PROCESS, 0)
    assert _nice_after("SimClock()") == base
    raised = _nice_after("RealClock()")
    assert raised == min(base, -5) if os.geteuid() == 0 else raised == base
