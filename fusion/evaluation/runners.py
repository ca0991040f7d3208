"""Where work runs: in this process, or on dask.distributed workers.

The Monte Carlo campaigns run one task per trial through a :class:`TrialRunner`
(:func:`trial_runner`; :mod:`fusion.evaluation.montecarlo`); the fleet of ``fusion
calibrate`` (many sets at once, :mod:`fusion.tools.calibrate`) submits its own tasks to
the client :func:`dask_client` connects. Either way the cluster is a local one of a
process per core, started and shut down here, or a running one reached at its
scheduler's address and left running.

A runner only decides where ``work(trial, spec)`` runs, never what it computes: the
results do not depend on it (only run times do). Dask is imported when a cluster is
asked for, not before (it costs a cold start).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Protocol, TypeVar

from fusion.errors import UsageError

if TYPE_CHECKING:
    from dask.distributed import Client

#: Below this many trials a campaign runs in-process unless a scheduler is given.
SERIAL_BELOW = 8
#: How long to try to reach a given scheduler [s].
SCHEDULER_TIMEOUT_S = 10.0

Spec = TypeVar("Spec")
Result = TypeVar("Result")
#: What runs for each trial: ``work(trial, spec)``, a module-level function (Dask pickles it).
Work = Callable[[int, Spec], Result]
#: Called after each trial (a progress bar's step).
Done = Callable[[], None]


class TrialRunner(Protocol):
    """Runs ``work(trial, spec)`` for trials of a campaign and returns their results in
    any order."""

    #: ``serial`` or ``dask``, for the report.
    kind: str

    def run(
        self, work: Work[Spec, Result], spec: Spec, trials: Sequence[int], done: Done
    ) -> list[Result]:
        """Run the trials; call ``done()`` after each."""
        ...


class SerialRunner:
    """Runs the trials one after the other in this process."""

    kind = "serial"

    def run(
        self, work: Work[Spec, Result], spec: Spec, trials: Sequence[int], done: Done
    ) -> list[Result]:
        """``work(trial, spec)`` of each trial in turn, in trial order."""
        results = []
        for trial in trials:
            results.append(work(trial, spec))
            done()
        return results


class DaskRunner:
    """Runs one task per trial on a dask.distributed cluster (the spec is broadcast once)."""

    kind = "dask"

    def __init__(self, client: Client) -> None:
        self.client = client

    def run(
        self, work: Work[Spec, Result], spec: Spec, trials: Sequence[int], done: Done
    ) -> list[Result]:
        """``work(trial, spec)`` of each trial as a task, results in the order they finish;
        the tasks left are cancelled when one fails (or the caller stops)."""
        from dask.distributed import as_completed

        spec_future = self.client.scatter(spec, broadcast=True, hash=False)
        token = uuid.uuid4().hex[:12]
        futures = self.client.map(
            work,
            list(trials),
            spec=spec_future,
            key=[f"fusion-trial-{token}-{t}" for t in trials],
        )
        results = []
        try:
            for _, result in as_completed(futures, with_results=True):
                results.append(result)
                done()
        finally:
            self.client.cancel([*futures, spec_future])
        return results


def default_workers() -> int:
    """Workers of the default local cluster: one process per core."""
    return os.cpu_count() or 2


@contextmanager
def dask_client(*, scheduler: str | None = None, n_workers: int | None = None) -> Iterator[Client]:
    """A dask.distributed client, closed on exit.

    Without ``scheduler`` a :class:`~dask.distributed.LocalCluster` of ``n_workers``
    processes (default: :func:`default_workers`), one thread each, on the loopback, is
    started and shut down on exit; with ``scheduler`` (``tcp://host:port``) the client
    connects to that running cluster (trying for :data:`SCHEDULER_TIMEOUT_S`) and leaves
    it running.

    Raises:
        UsageError: the scheduler cannot be reached.
    """
    from dask.distributed import Client, LocalCluster

    if scheduler is not None:
        with _connect(scheduler) as client:
            yield client
        return
    with (
        LocalCluster(
            n_workers=n_workers or default_workers(),
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def _connect(scheduler: str) -> Client:
    """A client of the running cluster at ``scheduler``.

    Raises:
        UsageError: it cannot be reached within :data:`SCHEDULER_TIMEOUT_S`.
    """
    from dask.distributed import Client

    try:
        return Client(scheduler, timeout=f"{SCHEDULER_TIMEOUT_S}s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise UsageError(
            f"cannot connect to the dask scheduler ({type(exc).__name__})",
            path="--scheduler",
            value=scheduler,
            expected="the address of a running scheduler, e.g. tcp://host:8786",
        ) from exc


@contextmanager
def trial_runner(
    *, scheduler: str | None = None, serial: bool = False, n_workers: int | None = None
) -> Iterator[TrialRunner]:
    """A runner: in-process with ``serial``, else one on the client of
    :func:`dask_client` (a local cluster, or the running one at ``scheduler``), closed
    on exit.

    Raises:
        UsageError: the scheduler cannot be reached.
    """
    if serial:
        yield SerialRunner()
        return
    with dask_client(scheduler=scheduler, n_workers=n_workers) as client:
        yield DaskRunner(client)
