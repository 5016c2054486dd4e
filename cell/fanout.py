"""A sweep's tasks (one simulated run, episode or scene each) in this process, on local
worker processes (`--workers N`) or on a Ray cluster (`--ray [ADDRESS]`).

`map_ordered` yields the results in the order of the items whichever task finishes
first, so a seeded sweep prints the rows of its serial run. Worker processes are spawned,
not forked: the cell's module-level thread pool (cell/prefetch.py) and the native
libraries' threads (torch, open3d, MuJoCo) do not survive a fork. Each worker runs torch on
one thread, the cores being shared out among the workers (PolicyNet's outputs are
bit-identical on one or two threads).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import socket
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterable, Iterator

from cell import progress

LOCAL = "local"  # --ray without an address: a Ray instance started by this command
CONNECT_TIMEOUT_S = 10.0


class FanoutError(Exception):
    """What --ray asked for cannot be had: ray missing, or no cluster at the address."""


def add_args(p: argparse.ArgumentParser) -> None:
    """--workers N / --ray [ADDRESS] of a sweep command."""

    def workers(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = 0
        if n < 1:
            raise argparse.ArgumentTypeError(f"must be a whole number >= 1, got {text!r}")
        return n

    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=workers, default=1, metavar="N",
                   help="run the sweep on N local processes (default 1: in this one)")
    g.add_argument("--ray", nargs="?", const=LOCAL, metavar="ADDRESS",
                   help="run the sweep on the Ray cluster at ADDRESS (HEAD:6379), or without "
                        "ADDRESS on a local Ray started for this command")


def map_ordered(fn: Callable[[Any], Any], items: Iterable, workers: int = 1,
                ray_address: str | None = None, desc: str = "", unit: str = "task") -> Iterator:
    """fn(item) for every item, yielded in the items' order; on `workers` spawned processes
    when > 1, on Ray when `ray_address` is given (LOCAL: a local Ray). fn must be picklable
    (a module-level function or a functools.partial of one). A progress bar counts the
    finished tasks."""
    items = list(items)
    with progress.bar(len(items), desc, unit) as bar:
        if ray_address is not None:
            yield from _on_ray(fn, items, ray_address, bar)
        elif workers > 1 and len(items) > 1:
            yield from _on_processes(fn, items, workers, bar)
        else:
            for item in items:
                result = fn(item)
                bar.update()
                yield result


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


def _in_order(handles: list, wait_some: Callable[[list], tuple[list, list]],
              result: Callable[[Any], Any], bar) -> Iterator:
    """Each handle's result in turn, the bar ticking as any of them finishes."""
    pending = list(handles)
    for h in handles:
        while h in pending:
            done, pending = wait_some(pending)
            bar.update(len(done))
        yield result(h)


def _on_processes(fn, items: list, workers: int, bar) -> Iterator:
    pool = ProcessPoolExecutor(min(workers, len(items)), initializer=_one_thread,
                               mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = [pool.submit(fn, item) for item in items]

        def wait_some(pending: list) -> tuple[list, list]:
            done, left = wait(pending, return_when=FIRST_COMPLETED)
            return list(done), [f for f in pending if f in left]

        yield from _in_order(futures, wait_some, lambda f: f.result(), bar)
    finally:
        pool.shutdown(cancel_futures=True)


def _ray_task(fn, item, cwd: str):
    # Ray workers start where their node's Ray did; the sweep's relative paths (configs/,
    # models/) need the project folder, at the same path on every machine.
    if not os.path.isdir(cwd):
        raise FileNotFoundError(f"{socket.gethostname()} has no {cwd}: install the project at "
                                f"the same path on every machine of the cluster")
    os.chdir(cwd)
    _one_thread()
    return fn(item)


def _on_ray(fn, items: list, address: str, bar) -> Iterator:
    ray = _ray(address)
    task = ray.remote(_ray_task)
    cwd = os.getcwd()
    refs = [task.remote(fn, item, cwd) for item in items]

    def wait_some(pending: list) -> tuple[list, list]:
        return ray.wait(pending, num_returns=1)

    try:
        yield from _in_order(refs, wait_some, ray.get, bar)
    except BaseException:  # a failed task or an abandoned sweep: stop the others
        for ref in refs:
            ray.cancel(ref)
        raise


def _ray(address: str):
    """The ray module, connected to `address` (or to a new local instance)."""
    try:
        import ray
    except ImportError:
        raise FanoutError("--ray needs the ray package: pip install -e '.[ray]' (scripts/setup.sh "
                          "installs it)") from None
    if ray.is_initialized():
        return ray
    if address != LOCAL:
        _check_reachable(address)
    try:
        # Workers' output would reach this process's stdout and spoil its JSON.
        ray.init(address=address, log_to_driver=False)
    except Exception as exc:  # Ray's own errors name what failed; one line is enough
        raise FanoutError(f"--ray {address}: cannot start or join Ray ({exc})") from None
    return ray


def _check_reachable(address: str) -> None:
    """FanoutError unless HOST:PORT takes a connection within CONNECT_TIMEOUT_S (ray.init
    itself waits forever on an unreachable address)."""
    host, _, port = address.split("://")[-1].rpartition(":")
    if not (host and port.isdigit()):
        return  # "auto" and the like: Ray looks the address up itself
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise FanoutError(f"--ray {address}: no Ray cluster reachable there within "
                          f"{CONNECT_TIMEOUT_S:.0f} s ({exc}); start one with `ray start --head` "
                          f"on that machine") from None
