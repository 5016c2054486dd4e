import pytest
from transitions import MachineError

from cell.machine import CYCLE_STATES, State, attach_machine


class Model:
    def __init__(self):
        self.paused_from = None
        self.log = []
        attach_machine(self)

    def on_transition(self, event):
        self.log.append((event.event.name, event.transition.source, event.transition.dest))

    def remember_paused_from(self, event):
        self.paused_from = self.state


def walk_to(m, target: State):
    m.start()
    for trig in ("captured", "detected", "selected", "approached", "caught", "lifted", "placed"):
        if m.state is target:
            return
        m.trigger(trig)


def test_a_full_cycle_and_the_end_of_alg1():
    m = Model()
    walk_to(m, State.retreating)
    m.retreated()
    assert m.state is State.capturing
    m.captured(), m.detected(), m.nothing_left()
    assert m.state is State.done
    assert m.log[0] == ("start", "idle", "capturing") and len(m.log) == 12


def test_a_miss_retreats_and_recaptures():
    m = Model()
    walk_to(m, State.grasping)
    m.missed()
    m.retreated()
    assert m.state is State.capturing


@pytest.mark.parametrize("where", CYCLE_STATES)
def test_resume_returns_to_the_state_that_was_paused(where):
    m = Model()
    walk_to(m, where)
    m.pause()
    assert m.state is State.paused
    m.resume()
    assert m.state is where


@pytest.mark.parametrize("where", [State.idle, State.approaching, State.paused, State.done])
def test_estop_from_anywhere_and_only_reset_leaves_it(where):
    m = Model()
    if where is State.paused:
        walk_to(m, State.lifting)
        m.pause()
    elif where is not State.idle:
        walk_to(m, State.approaching)
        if where is State.done:
            m.estop(), m.reset(), m.start(), m.captured(), m.detected(), m.nothing_left()
    assert m.state is where
    m.estop()
    with pytest.raises(MachineError):
        m.start()
    with pytest.raises(MachineError):
        m.resume()
    m.reset()
    assert m.state is State.idle


def test_fault_needs_reset_and_invalid_triggers_are_refused():
    m = Model()
    walk_to(m, State.grasping)
    m.fail()
    assert m.state is State.fault
    with pytest.raises(MachineError):
        m.retreated()
    m.reset()
    assert m.state is State.idle
    with pytest.raises(MachineError):
        m.reset()  # nothing to reset from idle
