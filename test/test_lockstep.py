"""avic_ros.lockstep: the stamp guard of every node and who went silent."""
import pytest

from avic_ros.lockstep import (AHEAD, NEW, REPEAT, STALE, Resends, StepAnswers, StepUnanswered, classify,
                                       drop_reason, unanswered)

MS = 1_000_000


def test_classify_a_stamp_against_the_step_answered_last_and_the_clock():
    assert classify(5 * MS, 4 * MS, 5 * MS) == NEW
    assert classify(4 * MS, 4 * MS, 5 * MS) == REPEAT      # a resent step: answered from the cache
    assert classify(3 * MS, 4 * MS, 5 * MS) == STALE
    assert classify(6 * MS, 4 * MS, 5 * MS) == AHEAD       # no step of this run yet
    assert classify(0, -1, 0) == NEW                       # step 0, nothing answered, clock at 0
    assert classify(9 * MS, 4 * MS, None) == NEW           # no clock to compare with
    assert "ahead of this node's clock (0.005000 s" in drop_reason("/wrench", 6 * MS, AHEAD, 4 * MS, 5 * MS)
    assert "0.004000 s is answered already" in drop_reason("/wrench", 3 * MS, STALE, 4 * MS, 5 * MS)


def test_step_answers_name_the_first_silent_node_of_the_chain():
    answers = StepAnswers()
    assert answers.silent(0) == "no /wrench stamped 0.000000 s (none yet): ft_sensor_driver went silent"
    for topic in ("/wrench", "/commanded_pose", "/joint_command"):
        answers.saw(topic, 2 * MS)
    answers.saw("/wrench", 3 * MS)
    answers.saw("/wrench", 1 * MS)                          # older: the newest stays
    assert answers.silent(3 * MS) == ("no /commanded_pose stamped 0.003000 s after the /wrench (newest 0.002000 s): "
                                      "impedance_controller went silent")
    answers.saw("/commanded_pose", 3 * MS)
    assert unanswered(3, 3 * MS, 25, 0.2, answers) == (
        "step 3 (0.003000 s) unanswered after 25 resends (5 s): no /joint_command stamped 0.003000 s after the "
        "/commanded_pose (newest 0.002000 s): ik_resolver went silent")


def test_step_answers_name_the_node_that_answered_nothing_after_the_last_command():
    """For servo_bridge's free-run watchdog, which said only `QUICK_STOP: command watchdog` when
    an F/T dropout left the steps without /wrench: stamps on the wall clock, counted from the
    run's first."""
    t0 = 1_798_000_000 * 10**9
    answers = StepAnswers()
    assert answers.quiet_after(t0) == ""                    # nothing seen: nothing to tell by
    for topic in ("/wrench", "/commanded_pose", "/joint_command"):
        answers.saw(topic, t0 + 2 * MS)
    assert answers.quiet_after(t0 + 2 * MS, t0) == "nothing on /wrench after 0.002000 s: ft_sensor_driver went silent"
    answers.saw("/wrench", t0 + 5 * MS)
    answers.saw("/commanded_pose", t0 + 5 * MS)
    assert answers.quiet_after(t0 + 2 * MS, t0) == "nothing on /joint_command after 0.002000 s: ik_resolver went silent"


def test_resends_fall_due_after_the_timeout_are_free_while_held_and_end_at_the_limit():
    resends = Resends(timeout_s=60.0, limit=2)
    assert 59.0 < resends.left_s() <= 60.0                 # just sent: none due for a minute
    why = "step 7 unanswered after {} resends".format
    resends.take(why, held=True)
    resends.take(why, held=True)                           # held at step 0: not counted
    assert (resends.count, resends.total) == (0, 2)
    resends.take(why)
    resends.take(why)
    with pytest.raises(StepUnanswered, match="^step 7 unanswered after 2 resends$"):
        resends.take(why)
    assert (resends.count, resends.total) == (2, 4)
    resends.sent()                                         # the next step: its own count
    resends.take(why)
    assert (resends.count, resends.total) == (1, 5)
    assert Resends(timeout_s=0.0, limit=1).left_s() <= 0.0


def test_a_resent_step_is_answered_again_with_the_same_messages():
    from avic_ros.node import StepReply

    sent = []

    class Publisher:
        def __init__(self, topic):
            self.topic = topic

        def publish(self, msg):
            sent.append((self.topic, msg))

    reply = StepReply(Publisher("/commanded_pose"), Publisher("/impedance_controller/mode"))
    reply.resend()                       # nothing answered yet: nothing to send again
    assert sent == [] and reply.ns == -1
    reply.send(4 * MS, ("pose k=4", "mode k=4"))
    reply.resend()
    assert reply.ns == 4 * MS
    assert sent == [("/commanded_pose", "pose k=4"), ("/impedance_controller/mode", "mode k=4")] * 2


def test_the_observers_messages_of_a_step_are_built_later_and_resent_with_its_answer():
    """StepReply.send(ns, answer, observed): the answer goes now, observed() is built and sent
    through `later` (AvicNode.after_answer), and a resend repeats both."""
    from avic_ros.node import StepReply

    sent, queued = [], []

    class Publisher:
        def __init__(self, topic):
            self.topic = topic

        def publish(self, msg):
            sent.append((self.topic, msg))

    reply = StepReply(Publisher("/commanded_pose"), Publisher("/impedance_controller/mode"), later=queued.append)
    reply.send(4 * MS, ("pose k=4",), lambda: ("mode k=4",))
    assert sent == [("/commanded_pose", "pose k=4")] and len(queued) == 1
    queued.pop()()
    reply.resend()
    assert sent == [("/commanded_pose", "pose k=4"), ("/impedance_controller/mode", "mode k=4")] * 2
