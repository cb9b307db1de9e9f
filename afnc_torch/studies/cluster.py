"""Work spread over a Dask cluster: a client for an existing scheduler, and a ``map`` that runs there.

``afnc tasks --scheduler ADDRESS`` and ``afnc tune --scheduler ADDRESS`` connect with
:func:`dask_client` (``dask.distributed.Client(ADDRESS)``) to a cluster started elsewhere (Slurm with
dask-jobqueue, Kubernetes with the Dask operator, ``dask scheduler`` + ``dask worker`` by hand; see
docs/sweeps.md) and hand :func:`dask_map`'s map to :func:`~afnc_torch.studies.tasks.run_tasks` in place of the
local process pool. Each task's run is a pure function of its arguments, so the results are the local
pool's, bit for bit. Dask is optional (``pip install 'afnc-torch[dask]'``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator

__all__ = ["CONNECT_TIMEOUT", "dask_client", "dask_map", "require_distributed"]

#: how long :func:`dask_client` waits for the scheduler to answer
CONNECT_TIMEOUT = "10s"


def require_distributed():
    """The ``distributed`` module, or ModuleNotFoundError saying how to install it."""
    try:
        import distributed
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "--scheduler needs Dask's distributed scheduler, an optional dependency: "
            "pip install 'afnc-torch[dask]'"
        ) from None
    return distributed


def dask_client(address: str, timeout: str | None = None):
    """``distributed.Client(address)``; ValueError naming the address if no scheduler answers there
    within ``timeout`` (default :data:`CONNECT_TIMEOUT`)."""
    distributed = require_distributed()
    if not isinstance(address, str) or not address:
        raise ValueError(f"--scheduler needs a scheduler address (e.g. tcp://host:8786), got {address!r}")
    try:
        return distributed.Client(address, timeout=timeout or CONNECT_TIMEOUT)
    except (OSError, TimeoutError) as exc:
        raise ValueError(f"--scheduler {address}: no Dask scheduler answered ({exc})") from None


def dask_map(client) -> Callable[[Callable, Iterable], Iterator]:
    """A ``map(fn, items)`` that submits ``fn(item)`` for every item to the client's cluster and yields
    the results as they complete (any order; ``run_tasks`` sorts them by task index). ``pure=False``:
    every item runs, none is taken from Dask's cache of earlier results."""
    distributed = require_distributed()

    def run(fn: Callable, items: Iterable) -> Iterator:
        futures = client.map(fn, list(items), pure=False)
        try:
            for fut in distributed.as_completed(futures):
                yield fut.result()
        finally:
            client.cancel([f for f in futures if not f.done()])

    return run
