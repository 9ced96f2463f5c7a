"""The evaluator's parameter requests are resent until answered: a first reply can be lost under load."""

from rclpy.task import Future

from mcsps_ros.nodes.ros_evaluator import RESEND_AFTER, ResentCall


class RecordingClient:
    """The part of an rclpy client that ResentCall uses, keeping what was sent and withdrawn."""

    def __init__(self):
        self.sent, self.removed = [], []

    def call_async(self, request):
        future = Future()
        self.sent.append((request, future))
        return future

    def remove_pending_request(self, future):
        self.removed.append(future)


def test_a_request_is_resent_until_a_copy_is_answered():
    client = RecordingClient()
    call = ResentCall(client, "get benchmark", now=10.0)
    assert call.poll(10.0) is None and call.poll(10.0 + RESEND_AFTER * 0.99) is None
    assert len(client.sent) == 1  # not before RESEND_AFTER
    assert call.poll(10.0 + RESEND_AFTER) is None
    assert [r for r, _ in client.sent] == ["get benchmark", "get benchmark"]
    assert call.poll(10.0 + 1.5 * RESEND_AFTER) is None and len(client.sent) == 2
    client.sent[1][1].set_result("pendulum")  # the copy is answered, the first reply was lost
    assert call.poll(10.0 + 1.6 * RESEND_AFTER) == "pendulum"
    assert client.removed == [client.sent[0][1]]  # the unanswered copy is withdrawn
    assert call.poll(10.0 + 5 * RESEND_AFTER) == "pendulum" and len(client.sent) == 2  # answered: no more copies
    assert call.sent == 10.0  # the first send: what the caller's timeout counts from


def test_a_late_answer_to_the_first_copy_counts_and_cancel_withdraws_every_copy():
    client = RecordingClient()
    call = ResentCall(client, "set policy", now=0.0)
    call.poll(RESEND_AFTER)
    call.poll(2 * RESEND_AFTER)
    assert len(client.sent) == 3
    client.sent[0][1].set_result("ok")
    assert call.poll(2.1 * RESEND_AFTER) == "ok"
    assert client.removed == [client.sent[1][1], client.sent[2][1]]
    other = ResentCall(client, "again", now=0.0)
    other.poll(RESEND_AFTER)
    other.cancel()
    assert client.removed[-2:] == [client.sent[3][1], client.sent[4][1]]
