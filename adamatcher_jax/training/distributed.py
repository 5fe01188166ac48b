"""Multi-process data parallelism with `jax.distributed` (JAX's multi-controller runtime).

Every process runs the same program; `jax.devices()` are then the devices of all processes and the
training step is one SPMD program over a mesh of all of them. What differs per process:
* its share of each global batch: process p of n reads pairs [p * b, (p + 1) * b) of every global
  batch of n * b pairs (`ProcessShard`), so the processes together see exactly the stream one
  process would read, and the data-iterator state (`next_index` in local pairs) is the same on
  every process -- one checkpoint resumes them all;
* host <-> device transfers: a process only touches its own devices (`step.shard_batch`,
  `step.replicate` work across processes; `to_host` reads replicated arrays back).
Checkpoints are written by all processes together (orbax coordinates them; arrays are written
once) and restored by all; logs, TensorBoard and model.npz by process 0 only.

Configuration: `initialize(coordinator, num_processes, process_id)` or the environment variables
JAX_COORDINATOR_ADDRESS (host:port of process 0), JAX_NUM_PROCESSES, JAX_PROCESS_ID; CPU
processes talk through gloo collectives.

Compilation cache: JAX's persistent cache is written by process 0 only, and on CPU (jax 0.10.2,
measured) the cache key includes a topology fingerprint that differs per process, so every
process but 0 compiles the step again at each launch (about 45 s for the tiny preset on one core
here) while process 0 loads it; `jax_share_binary_between_hosts` cannot help there (it shares
under the differing keys). Expect that start-up cost on restarts.
"""

from __future__ import annotations

import os

import jax
import numpy as np

ENV = ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None) -> bool:
    """Join a multi-process run (arguments, else the JAX_* environment variables). Returns True when
    this is a multi-process run; does nothing for a single process. Call before any computation."""
    coordinator = coordinator or os.environ.get(ENV[0])
    num_processes = num_processes if num_processes is not None else _env_int(ENV[1])
    process_id = process_id if process_id is not None else _env_int(ENV[2])
    given = [coordinator is not None, num_processes is not None, process_id is not None]
    if not any(given):
        return False
    if not all(given):
        raise ValueError(
            "a multi-process run needs the coordinator address, the process count and this process's index "
            "(--coordinator/--num-processes/--process-id or JAX_COORDINATOR_ADDRESS/JAX_NUM_PROCESSES/JAX_PROCESS_ID)"
        )
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"process id {process_id} must be in [0, {num_processes}) and the process count >= 1")
    if num_processes == 1:
        return False
    # CPU devices of different processes talk through gloo (affects only the CPU client)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    return True


def _env_int(name):
    v = os.environ.get(name)
    if v is None:
        return None
    try:
        return int(v)
    except ValueError:
        raise ValueError(f"environment variable {name} must be a whole number, got {v!r}") from None


def is_main() -> bool:
    return jax.process_index() == 0


class ProcessShard:
    """This process's share of a random-access source, batch by batch: local item i * b + j is
    global item i * (n * b) + p * b + j (b = local batch, n processes, p = this process)."""

    def __init__(self, source, local_batch: int, process_index: int, process_count: int):
        self.source, self.b, self.p, self.n = source, local_batch, process_index, process_count

    def __len__(self):
        return len(self.source) // (self.n * self.b) * self.b

    def __getitem__(self, i: int):
        step, j = divmod(int(i), self.b)
        return self.source[step * self.n * self.b + self.p * self.b + j]

    def __repr__(self):
        return f"ProcessShard({self.source!r}, batch {self.b}, process {self.p} of {self.n})"


def to_host(tree):
    """Numpy copies of (replicated) arrays, also of arrays spanning other processes' devices."""

    def local(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            return x.addressable_data(0)
        return x

    # one device_get for the whole tree: it starts every copy before waiting on any (a state has
    # ~2000 leaves; one blocking copy per leaf cost seconds per checkpoint)
    return jax.tree.map(np.asarray, jax.device_get(jax.tree.map(local, tree)))
