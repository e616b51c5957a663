"""The automation every stack ships: a flow run whose heartbeats stop is marked Crashed.

A worker that dies with its flow run (its host gone, its processes killed) leaves the run
Running for ever: nothing is left to report its end. Workers run their flow runs with heartbeats
(``PREFECT_FLOWS_HEARTBEAT_FREQUENCY``, :data:`HEARTBEAT_S`; ``ace stack`` and compose set it),
and this Prefect automation (Prefect's recipe for "zombie" runs) changes a run that sent a
heartbeat but then neither another one nor an end state for :data:`SILENCE_S` to Crashed: about
two minutes after its worker died. A sweep waiting on that cell then submits it again
(flows/sweep.py).

    python -m ops.automations      # against $PREFECT_API_URL (compose's deploy job runs it)
"""

from __future__ import annotations

import inspect
from datetime import timedelta

NAME = "ace: crash flow runs whose heartbeats stopped"
HEARTBEAT_S = 30  # Prefect's smallest allowed heartbeat period
SILENCE_S = 90  # three missed heartbeats


def ensure_zombie_automation() -> str:
    """Create the automation unless one of its name exists; returns its id."""
    from prefect.automations import Automation
    from prefect.client.schemas.objects import StateType
    from prefect.events.actions import ChangeFlowRunState
    from prefect.events.schemas.automations import EventTrigger, Posture
    from prefect.events.schemas.events import ResourceSpecification

    try:
        found = Automation.read(name=NAME)
        assert not inspect.isawaitable(found)  # sync code: Prefect's dispatch returns the automation
        return str(found.id)
    except ValueError:  # not found
        pass
    automation = Automation(
        name=NAME,
        description="A flow run whose heartbeats stopped (its worker died) is marked Crashed (ops/automations.py).",
        trigger=EventTrigger(
            after={"prefect.flow-run.heartbeat"},
            expect={"prefect.flow-run.heartbeat", "prefect.flow-run.Completed", "prefect.flow-run.Failed",
                    "prefect.flow-run.Cancelled", "prefect.flow-run.Crashed"},
            match=ResourceSpecification({"prefect.resource.id": ["prefect.flow-run.*"]}),
            for_each={"prefect.resource.id"},
            posture=Posture.Proactive,
            threshold=1,
            within=timedelta(seconds=SILENCE_S),
        ),
        actions=[ChangeFlowRunState(state=StateType.CRASHED,
                                    message=f"no heartbeat for {SILENCE_S} s: its worker died (ops/automations.py)")],
    )
    created = automation.create()
    assert not inspect.isawaitable(created)
    return str(created.id)


if __name__ == "__main__":
    print(ensure_zombie_automation())
