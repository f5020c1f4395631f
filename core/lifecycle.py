"""The job lifecycle: which state changes are allowed, and what each one writes.

Every state a job record takes is written here, by :func:`apply` (the API's
create, cancel and retry, the worker's start and finish, the tiled fan-out and
merge, the reaper's requeue), so the rules live in one place::

    queued ──start──▶ running ──succeed──▶ succeeded
      │  ▲              │ │ ▲
      │  └───requeue────┘ │ └─start (redelivered)
      │                   ├──degrade─▶ degraded ──┐
      │                   ├──fail──▶ failed ──────┤
      └──cancel/fail──────┴─cancel─▶ cancelled ───┴─retry──▶ queued

``degraded`` is a result that was stored (mesh and report, downloadable like a
succeeded job's) whose self-check (``report["self_check"]``) failed: its
reasons are in ``warnings`` and ``error``, so it is never shown as a success.

A refused change raises :class:`TransitionRefused` before anything is touched,
so a caller inside ``JobStore.update`` writes nothing: a refused retry keeps a
pending cancel.

Cancel (:func:`cancel`): a queued job ends ``cancelled`` at once; a running job
gets ``cancel_requested`` and its worker stops it (the live flag in Redis is
what the worker polls); a finished job is left as it is (refused, unless a
cancel was already requested: asking twice is not a conflict).
Retry (:func:`retry`): only a failed, degraded or cancelled job, back to ``queued`` with
its error, timestamps and cancel request cleared.

A job's end has one hook: :meth:`core.jobs.JobStore.update`, through which every
:func:`apply` is written, calls :func:`core.webhooks.job_ended` once it has stored
a change into a terminal state (the webhook is queued, the quota slot released).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from .jobs import TERMINAL, JobRecord, JobState, now_iso

__all__ = [
    "TERMINAL",
    "TRANSITIONS",
    "Event",
    "JobState",
    "Transition",
    "TransitionRefused",
    "allowed",
    "apply",
    "cancel",
    "retry",
]

Q, R, S, D, F, C = (
    JobState.QUEUED,
    JobState.RUNNING,
    JobState.SUCCEEDED,
    JobState.DEGRADED,
    JobState.FAILED,
    JobState.CANCELLED,
)


class Event(StrEnum):
    START = "start"  # a worker (or the tiled fan-out) begins; also a redelivery of a running job
    SUCCEED = "succeed"  # outputs stored
    DEGRADE = "degrade"  # outputs stored, but the result's self-check failed
    FAIL = "fail"  # the pipeline, the tiling, storage or the broker gave up
    CANCEL = "cancel"  # a queued job cancelled by the API, a flagged job stopped by its worker
    REQUEUE = "requeue"  # the reaper: the worker holding the job died
    RETRY = "retry"  # the API: a failed or cancelled job queued again


@dataclass(frozen=True)
class Transition:
    sources: frozenset[JobState]
    target: JobState


#: The one table of allowed state changes.
TRANSITIONS: dict[Event, Transition] = {
    Event.START: Transition(frozenset({Q, R}), R),
    Event.SUCCEED: Transition(frozenset({R}), S),
    Event.DEGRADE: Transition(frozenset({R}), D),
    Event.FAIL: Transition(frozenset({Q, R}), F),
    Event.CANCEL: Transition(frozenset({Q, R}), C),
    Event.REQUEUE: Transition(frozenset({R}), Q),
    Event.RETRY: Transition(frozenset({F, C, D}), Q),
}


class TransitionRefused(ValueError):
    """``event`` is not allowed from the record's state; nothing was changed."""

    def __init__(self, rec: JobRecord, event: Event, message: str | None = None) -> None:
        self.job_id, self.state, self.event = rec.id, JobState(rec.state), Event(event)
        super().__init__(message or f"job {rec.id} is {rec.state}: cannot {event}")


def allowed(state: str, event: Event) -> bool:
    return JobState(state) in TRANSITIONS[event].sources


def apply(
    rec: JobRecord,
    event: Event,
    *,
    stage: str | None = None,
    error: str | None = None,
    worker: str | None = None,
    count_attempt: bool = False,
    warnings: list[str] | None = None,
) -> JobRecord:
    """Apply ``event`` to ``rec`` in place (state, stage, progress, timestamps, error,
    cancel request, attempts); TransitionRefused, with ``rec`` untouched, when the
    table does not allow it.

    ``stage`` names the first stage of a start (``fetch``; ``tile`` for a tiled
    job); ``count_attempt`` counts a start as an attempt (the single-run worker
    does, the tiled fan-out does not); ``error`` is a failure's or cancel's reason.
    """
    event = Event(event)
    if not allowed(rec.state, event):
        raise TransitionRefused(rec, event)
    rec.state = TRANSITIONS[event].target
    if event is Event.START:
        rec.stage, rec.progress = stage or "fetch", 0.0
        rec.started_at, rec.finished_at, rec.error = now_iso(), None, None
        rec.warnings = []
        if count_attempt:
            rec.attempts += 1
        if worker is not None:
            rec.worker = worker
    elif event is Event.SUCCEED:
        rec.stage, rec.progress, rec.finished_at = "done", 100.0, now_iso()
    elif event is Event.DEGRADE:
        rec.stage, rec.progress, rec.finished_at = "done", 100.0, now_iso()
        rec.warnings = list(warnings or [])
        rec.error = error or "degraded result: " + "; ".join(rec.warnings)
    elif event is Event.FAIL:
        rec.error, rec.finished_at = error, now_iso()
    elif event is Event.CANCEL:
        rec.stage, rec.error, rec.finished_at = "cancelled", error, now_iso()
    elif event is Event.REQUEUE:
        rec.stage = stage or "requeued after worker loss"
    elif event is Event.RETRY:
        rec.stage, rec.progress = "queued", 0.0
        rec.error, rec.cancel_requested, rec.warnings = None, False, []
        rec.started_at = rec.finished_at = None
    return rec


def cancel(rec: JobRecord) -> bool:
    """The API's cancel; True when ``rec`` was changed (write it), False when a
    cancel was already requested of a finished job (nothing to do).

    Queued: cancelled at once. Running: ``cancel_requested`` (its worker stops
    it). Finished: TransitionRefused, unless a cancel was requested before.
    """
    if rec.state in TERMINAL:
        if rec.cancel_requested:
            return False
        raise TransitionRefused(rec, Event.CANCEL, f"job {rec.id} is already {rec.state}")
    rec.cancel_requested = True
    if rec.state == JobState.QUEUED:
        apply(rec, Event.CANCEL, error="cancelled before it started")
    return True


def retry(rec: JobRecord) -> JobRecord:
    """The API's retry: a failed or cancelled job back to the queue; any other
    state is refused and keeps everything, a pending cancel included."""
    if not allowed(rec.state, Event.RETRY):
        raise TransitionRefused(
            rec,
            Event.RETRY,
            f"only failed, degraded or cancelled jobs can be retried; this one is {rec.state}",
        )
    return apply(rec, Event.RETRY)
