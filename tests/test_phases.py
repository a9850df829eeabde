"""jaxseq._phases: one clock, phases that sum to the wall clock, nothing counted twice."""

import io

from jaxseq._phases import Phases


class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_parts_sum_to_the_wall_clock_and_nested_blocks_are_not_counted_twice():
    clock, out = _Clock(), io.StringIO()
    ph = Phases(out, clock=clock)
    clock.t += 1.0  # before any phase: "other"
    with ph("initial solution"):
        clock.t += 2.0
        with ph("grid DP"):  # nested: timed by the outer phase only
            clock.t += 3.0
    with ph("polish"):
        clock.t += 0.5
    with ph("polish"):  # a phase that runs twice is summed
        clock.t += 0.25
    assert ph.breakdown() == [("initial solution", 5.0), ("polish", 0.75), ("other", 1.0)]
    assert sum(s for _, s in ph.breakdown()) == ph.elapsed() == 6.75
    assert ph.line() == "wall 6.8 s = initial solution 5.0 + polish 0.8 + other 1.0"
    lines = out.getvalue().splitlines()
    assert lines[:2] == ["jaxseq: initial solution ...", "jaxseq: initial solution: 5.0 s"]
    assert not any("grid DP" in l for l in lines)


def test_silent_phases_print_nothing_and_call_the_end_hook(capsys):
    ended = []
    ph = Phases(None)
    ph.on_end = ended.append
    with ph("compile"):
        pass
    ph.say("hello")
    assert ended == ["compile"] and capsys.readouterr() == ("", "")
