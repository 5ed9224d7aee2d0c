"""SuctionEventLog alone: records seal and release transitions with their times."""


from station.events import SuctionEventLog
from station.suction import SuctionState


def _update(log: SuctionEventLog, context, time: float, suction: SuctionState) -> None:
    """Feeds one suction state and runs the log's update, as the simulator would."""
    context.SetTime(time)
    log.suction_state_input_port().FixValue(context, suction)
    log.ExecuteForcedEvents(context)


def test_records_seal_and_release():
    log = SuctionEventLog(period_s=0.01)
    context = log.CreateDefaultContext()
    sealed = SuctionState(sealed=True, body_index=3, body_name="cyl",
                          holding_force_N=18.8, seal_quality=0.9)
    _update(log, context, 0.0, SuctionState())
    _update(log, context, 0.5, sealed)
    _update(log, context, 0.6, sealed)
    _update(log, context, 1.0, SuctionState())
    events = log.events(context)
    assert [(e["t"], e["event"], e["body"]) for e in events] == [
        (0.5, "seal", "cyl"), (1.0, "release", "cyl")]
    assert events[0]["holding_force_N"] == 18.8


def test_switching_objects_logs_release_then_seal():
    log = SuctionEventLog(period_s=0.01)
    context = log.CreateDefaultContext()
    _update(log, context, 0.1, SuctionState(sealed=True, body_name="a"))
    _update(log, context, 0.2, SuctionState(sealed=True, body_name="b"))
    assert [(e["event"], e["body"]) for e in log.events(context)] == [
        ("seal", "a"), ("release", "a"), ("seal", "b")]
