"""A log of suction events (seal formed, seal lost) for run summaries."""

from pydrake.common.value import AbstractValue
from pydrake.systems.framework import Context, LeafSystem, State

from station.suction import SuctionState


class _Log(tuple):
    """An immutable tuple of events; Drake copies state often, so copies share it."""

    def __deepcopy__(self, memo: dict) -> "_Log":
        return self


class SuctionEventLog(LeafSystem):
    """Samples the gripper's suction_state and records each seal and release.

    .. pydrake_system::

        name: SuctionEventLog
        input_ports:
        - suction_state

    The log lives in the context's abstract state; read it with :meth:`events`.
    """

    def __init__(self, *, period_s: float):
        super().__init__()
        self._input = self.DeclareAbstractInputPort(
            "suction_state", AbstractValue.Make(SuctionState()))
        self._log_index = self.DeclareAbstractState(AbstractValue.Make(_Log()))
        self._sealed_index = self.DeclareAbstractState(AbstractValue.Make(None))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._record)
        self.DeclareForcedUnrestrictedUpdateEvent(self._record)  # For tests and callers.

    def suction_state_input_port(self):
        return self._input

    def events(self, context: Context) -> list[dict]:
        """The events so far: time, 'seal' or 'release', the body and the force."""
        return list(context.get_abstract_state(self._log_index).get_value())

    def _record(self, context: Context, state: State) -> None:
        suction: SuctionState = self._input.Eval(context)
        sealed_on = suction.body_name if suction.sealed else None
        previous = context.get_abstract_state(self._sealed_index).get_value()
        if sealed_on == previous:
            return
        log = list(context.get_abstract_state(self._log_index).get_value())
        time = round(context.get_time(), 4)
        if previous is not None:
            log.append({"t": time, "event": "release", "body": previous})
        if sealed_on is not None:
            log.append({"t": time, "event": "seal", "body": sealed_on,
                        "holding_force_N": round(suction.holding_force_N, 3),
                        "seal_quality": round(suction.seal_quality, 3)})
        state.get_mutable_abstract_state(self._log_index).set_value(_Log(log))
        state.get_mutable_abstract_state(self._sealed_index).set_value(sealed_on)
