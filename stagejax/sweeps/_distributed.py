"""Sweeps over several processes, on JAX's distributed runtime (`jax.distributed`).

Every process of the job runs the same `sweep` call. With the "threads" runner the batches still to
solve are dealt out round-robin (process p takes the p-th, (p + P)-th, ... of them); each process solves
its own with its threads and publishes every finished batch in the job's key-value store (the one
`jax.distributed` keeps on process 0's coordination service, which JAX itself uses to share compiled
programs between processes). Process 0 reads the others' batches as they arrive and writes every
checkpoint and file; every process ends with the whole table. Process 0 also decides what is left to do
(from its checkpoints) and solves the nominal case that every case starts from, and sends both to the
others, so a restarted job resumes from the batches process 0 has written and every process starts from
the same point, bit for bit. The "vmap" runner shards each batch over the devices of all processes
instead (`stagejax.sweeps.shard_batch`) and needs none of this.
"""

from __future__ import annotations

import io
import itertools
import re
import socket
import time

import jax
import numpy as np

from ._batches import read_arrays

# A generous wait for another process's batch: a peer that dies is reported by the coordination
# service's heartbeat long before this, which ends every process of the job.
_WAIT_MS = 24 * 3600 * 1000
_calls = itertools.count()


def initialize_distributed(
    coordinator: str, num_processes: int, process_id: int, timeout_s: int = 120
) -> None:
    """Join a job of `num_processes` processes whose process 0 listens at `coordinator` ("HOST:PORT").

    Call it in every process before anything else runs on JAX (then call `sweep` as usual). CPU
    collectives go through gloo. A single process (`num_processes=1`) needs no coordinator: nothing is
    done.

    Raises:
        ValueError: for a malformed address, a process count below 1 or a process id out of range.
        RuntimeError: when the coordinator cannot be reached (or, on process 0, not every process joins)
            within `timeout_s` seconds, or when JAX has already started (the message says which).
    """
    if not isinstance(num_processes, int) or isinstance(num_processes, bool) or num_processes < 1:
        raise ValueError(f"num_processes={num_processes!r} must be a positive integer.")
    if not isinstance(process_id, int) or isinstance(process_id, bool) or not 0 <= process_id < num_processes:
        raise ValueError(f"process_id={process_id!r} must be an integer in [0, {num_processes - 1}].")
    match = re.fullmatch(r"(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):([0-9]{1,5})", str(coordinator))
    if match is None or not 0 < int(match.group(2)) < 65536:
        raise ValueError(
            f"coordinator={coordinator!r}: expected HOST:PORT with a port in 1..65535 "
            "(e.g. 127.0.0.1:12355), the address process 0 listens at."
        )
    if not isinstance(timeout_s, int) or timeout_s < 1:
        raise ValueError(f"timeout_s={timeout_s!r} must be a positive integer (seconds).")
    if num_processes == 1:
        return
    if _joined():  # jax.distributed.initialize was called already (by the caller, or a sweep before)
        if (jax.process_count(), jax.process_index()) != (num_processes, process_id):
            raise RuntimeError(
                f"this process already belongs to a job as process {jax.process_index()} of "
                f"{jax.process_count()}, not {process_id} of {num_processes}."
            )
        return
    host, port = match.group(1).strip("[]"), int(match.group(2))
    # XLA ends the process without a Python error when it cannot reach the coordinator or bind its port,
    # so both are checked here first, where the message can name the address.
    started = time.monotonic()
    if process_id == 0:
        _check_port_free(port, coordinator)
    else:
        _wait_for_coordinator(host, port, coordinator, process_id, num_processes, timeout_s)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(
            coordinator_address=coordinator,
            num_processes=num_processes,
            process_id=process_id,
            initialization_timeout=max(1, int(timeout_s - (time.monotonic() - started))),
        )
    except Exception as err:  # XLA reports an unreachable coordinator as a bare runtime error
        text = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if "before any JAX" in str(err) or "already" in str(err):
            raise RuntimeError(
                f"cannot join the sweep job at {coordinator}: JAX has already started in this process "
                f"({text}); call stagejax.sweeps.initialize_distributed before anything else runs on JAX."
            ) from err
        who = "every process to join" if process_id == 0 else "the coordinator (process 0)"
        raise RuntimeError(
            f"process {process_id} of {num_processes}: waited {timeout_s} s for {who} at {coordinator} "
            f"and gave up ({text}). Start process 0 with the same --coordinator, check the host name and "
            "port, and that the port is open; --timeout sets the wait."
        ) from err


def _check_port_free(port: int, coordinator: str) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("", port))
        except OSError as err:
            raise RuntimeError(
                f"process 0 cannot listen at {coordinator}: port {port} is taken ({err.strerror}); "
                "give every process another --coordinator port."
            ) from err


def _wait_for_coordinator(host, port, coordinator, process_id, num_processes, timeout_s) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection(
                (host, port), timeout=max(0.1, min(5.0, deadline - time.monotonic()))
            ):
                return
        except OSError as err:
            if time.monotonic() >= deadline:
                raise RuntimeError(
                    f"process {process_id} of {num_processes}: nothing answered at {coordinator} within "
                    f"{timeout_s} s ({err.strerror or err}). Start process 0 with the same --coordinator, "
                    "check the host name and the port, and that the port is open; --timeout sets the wait."
                ) from err
            time.sleep(0.25)


def _runtime_client():
    """jax.distributed's client, or None before `jax.distributed.initialize` (JAX exposes no public
    handle to it)."""
    from jax._src import distributed

    return getattr(distributed.global_state, "client", None)


def _joined() -> bool:
    return _runtime_client() is not None


def _client():
    client = _runtime_client()
    if client is None:
        raise RuntimeError(
            "a sweep over several processes needs jax.distributed to be initialized "
            "(stagejax.sweeps.initialize_distributed)."
        )
    return client


def _pack(arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


def _unpack(data: bytes) -> dict[str, np.ndarray]:
    return read_arrays(io.BytesIO(data))


class Exchange:
    """The batches of one `sweep` call shared between the processes of a job (see the module docstring).

    Every process makes the same calls in the same order, so the keys (`stagejax/sweep/<call>/...`)
    agree without being sent.
    """

    def __init__(self, key: str):
        self.process, self.processes = jax.process_index(), jax.process_count()
        self._prefix = f"stagejax/sweep/{next(_calls)}/{key}"
        self._client = _client()

    @property
    def lead(self) -> bool:
        """Whether this process is process 0 (the one that decides, solves the nominal case and writes)."""
        return self.process == 0

    def share(self, name: str, arrays=None) -> dict[str, np.ndarray]:
        """Process 0's `arrays` under `name`, on every process (process 0 passes them, the others None)."""
        key = f"{self._prefix}/{name}"
        if self.lead:
            self._client.key_value_set_bytes(key, _pack(arrays))
            return dict(arrays)
        return _unpack(self._client.blocking_key_value_get_bytes(key, _WAIT_MS))

    def mine(self, todo: list[int]) -> list[int]:
        """This process's share of the batches in `todo`: round-robin by position."""
        return todo[self.process :: self.processes]

    def publish(self, b: int, arrays) -> None:
        """Make batch b's results readable by every process."""
        self._client.key_value_set_bytes(f"{self._prefix}/batch/{b}", _pack(arrays))

    def fetch(self, b: int) -> dict[str, np.ndarray]:
        """Batch b's results, once the process that solved it has published them (waits)."""
        return _unpack(self._client.blocking_key_value_get_bytes(f"{self._prefix}/batch/{b}", _WAIT_MS))
