"""The job life cycle as one table: which status changes are allowed, and who may make them.

Every status change of a job goes through `check_transition` (the SQL store calls it inside
the transaction that locked the row), so the table below is the whole state machine; a
change it does not list raises `ForbiddenTransition`.
"""

from __future__ import annotations

import enum
from types import MappingProxyType

from ._contract import IllegalTransition, JobStatus

__all__ = ["JOB_TRANSITIONS", "Actor", "ForbiddenTransition", "check_transition"]


class Actor(enum.StrEnum):
    """Who asks for a status change.

    `submitter`: the service acting for the job's owner (submit, cancel); `worker`: the
    process holding the job's lease (claim, finish, fail, cancelled, release); `supervisor`:
    whoever settles a job whose lease was lost (the reclaim sweep, `requeue`) or whose
    dataset turned out invalid while the job waited for it.
    """

    SUBMITTER = "submitter"
    WORKER = "worker"
    SUPERVISOR = "supervisor"


_Q, _R = JobStatus.QUEUED, JobStatus.RUNNING
_S, _F, _C = JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED

JOB_TRANSITIONS: MappingProxyType[tuple[JobStatus, JobStatus], frozenset[Actor]] = MappingProxyType(
    {
        (_Q, _R): frozenset({Actor.WORKER}),  # claim
        (_Q, _C): frozenset({Actor.SUBMITTER}),  # cancel before it ran
        (_Q, _F): frozenset({Actor.SUPERVISOR}),  # its dataset's value scan refused it
        (_R, _S): frozenset({Actor.WORKER}),  # finish
        (_R, _F): frozenset({Actor.WORKER, Actor.SUPERVISOR}),  # fail; lost on last attempt
        (_R, _C): frozenset({Actor.WORKER, Actor.SUPERVISOR}),  # cancel honoured; lost
        (_R, _Q): frozenset({Actor.WORKER, Actor.SUPERVISOR}),  # release; lost, retried
    }
)
"""(from status, to status) → the actors allowed to make that change; nothing else is."""


class ForbiddenTransition(IllegalTransition):
    """A status change the life-cycle table does not allow (for this actor).

    `job_id`, `current`, `target` and `actor` say which; the message names the `action`
    (``finish``, ``cancel``, ...) and why it is refused.
    """

    def __init__(
        self, job_id: str, current: JobStatus, target: JobStatus, actor: Actor, action: str
    ) -> None:
        self.job_id, self.current, self.target, self.actor = job_id, current, target, actor
        sources = sorted(
            start.value
            for (start, end), actors in JOB_TRANSITIONS.items()
            if end is target and actor in actors
        )
        if current.terminal:
            why = f"it already {current.value}, and a finished job never changes"
        elif sources:
            why = f"it is {current.value}, not {' or '.join(sources)}"
        else:
            why = f"the {actor.value} may never make a job {target.value}"
        super().__init__(f"cannot {action} job {job_id}: {why}")


def check_transition(
    job_id: str, current: JobStatus, target: JobStatus, actor: Actor, action: str
) -> None:
    """Raise `ForbiddenTransition` unless `actor` may move job `job_id` from `current` to
    `target`; `action` names what was asked, for the message."""
    if actor not in JOB_TRANSITIONS.get((current, target), frozenset()):
        raise ForbiddenTransition(job_id, current, target, actor, action)
