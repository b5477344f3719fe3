"""The Ray engine: the units of work of :class:`simdex.engines.local.LocalEngine`, on a cluster.

    >>> from simdex.engines.local import get_engine                          # doctest: +SKIP
    >>> Pool.build(root, out, engine=get_engine("ray", address="head:6379"))

Each item becomes one Ray task running ``fn(item)`` on any node. Units read their inputs from, and
write their outputs to, storage every node sees (a shared file system at the same path), so the
driver only assembles what the tasks wrote; results come back in item order whatever the
completion order, and the store is byte-identical to the local engine's. A task whose worker
process or node dies is run again (``max_retries``); an exception raised by ``fn`` itself is not
retried (it is a property of the input) and is re-raised in the driver as itself.

Ray is an optional extra (``pip install simdex[ray]``); nothing imports it unless this engine is
asked for. Items and results travel with Ray's own serialisation; nothing is written as a pickle.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from typing import Any

from simdex.errors import SimdexError

log = logging.getLogger(__name__)


def ray_module():
    """The ``ray`` module, or a :class:`SimdexError` saying how to install it."""
    try:
        import ray
    except ImportError as e:  # the optional extra is missing
        raise SimdexError("--engine ray needs Ray: pip install 'simdex[ray]'") from e
    return ray


def connect(address: str | None = None, workers: int | None = None) -> bool:
    """Join the cluster at ``address``, or start a local Ray instance when it is None.

    Parameters
    ----------
    address : ``host:port`` of a running cluster's head (``ray start --head``), "auto" for
        the cluster this machine belongs to, or None to start a private local instance
    workers : CPUs of the local instance (default: all cores); ignored with ``address``

    Returns
    -------
    True when this call started Ray (the caller owns it and may shut it down).
    """
    ray = ray_module()
    if ray.is_initialized():
        return False
    kwargs: dict[str, Any] = {"log_to_driver": False, "configure_logging": False}
    try:
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(address="local", num_cpus=workers, include_dashboard=False, **kwargs)
    except ConnectionError as e:
        raise SimdexError(f"cannot join the Ray cluster at {address!r}: {e}") from e
    res = ray.cluster_resources()
    log.info("ray: %s, %d nodes, %s CPUs", address or "local instance", len(ray.nodes()),
             res.get("CPU", 0))
    return True


class RayEngine:
    """Run units of work as Ray tasks (``map`` has the contract of ``LocalEngine.map``).

    Parameters
    ----------
    workers : most tasks in flight at once (default: no cap; Ray schedules by free CPUs);
        also the CPUs of a local instance started when ``address`` is None
    address : the cluster to join (see :func:`connect`)
    max_retries : times a task is run again after its worker process or node died
    """

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None,
                 max_retries: int = 3):
        self.workers = workers
        self.address = address
        self.max_retries = max_retries
        self._owns = connect(address, workers)

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any],
            progress: Callable[[int], None] | None = None) -> list[Any]:
        """``[fn(item) for item in items]``, computed as Ray tasks, in item order.

        ``progress(1)`` is called as each task finishes (in completion order).
        """
        ray = ray_module()
        items = list(items)
        if not items:
            return []
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries,
                            retry_exceptions=False)(_run_unit)
        fn_ref = ray.put(fn)  # shipped once, not with every task
        window = self.workers or len(items)
        results: list[Any] = [None] * len(items)
        pending: dict[Any, int] = {}
        nxt = 0
        while nxt < len(items) or pending:
            while nxt < len(items) and len(pending) < window:
                pending[remote.remote(fn_ref, items[nxt])] = nxt
                nxt += 1
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                results[pending.pop(ref)] = _get(ray, ref)
                if progress:
                    progress(1)
        return results

    def close(self) -> None:
        """Shut down the local Ray instance this engine started (a joined cluster stays up)."""
        ray = ray_module()
        if self._owns and ray.is_initialized():
            ray.shutdown()
        self._owns = False

    def __enter__(self) -> RayEngine:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _run_unit(fn: Callable[[Any], Any], item: Any) -> tuple[bool, Any]:
    """``(True, fn(item))`` in the worker, or ``(False, (path, reason))`` of an InputError
    (whose two-argument constructor Ray cannot rebuild from a raised exception)."""
    from simdex.errors import InputError

    try:
        return True, fn(item)
    except InputError as e:
        return False, (e.path, e.reason)


def _get(ray, ref):
    """``ray.get(ref)``, re-raising an exception of the unit itself as its own type."""
    from simdex.errors import InputError

    try:
        ok, value = ray.get(ref)
    except ray.exceptions.RayTaskError as e:
        cause = getattr(e, "cause", None)
        if isinstance(cause, Exception):
            raise cause from None
        raise
    if not ok:
        raise InputError(*value)
    return value
