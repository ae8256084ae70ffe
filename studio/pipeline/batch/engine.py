"""The batch engine: jobs on all cores of this machine or on a cluster, through Dask.

Where the jobs run (:class:`EngineOptions`):

- ``workers=N`` (default: the cores this process may use): a Dask ``LocalCluster`` of N
  single-threaded worker *processes* on this machine;
- ``workers=0``: serially in this process, without Dask (the reference the parallel runs
  are compared with, byte for byte, and the easiest to debug);
- ``scheduler="tcp://host:8786"``: a running Dask cluster (``dask scheduler`` and
  ``dask worker`` started by hand, a ``LocalCluster``, dask-gateway ...);
- ``cluster="slurm"``: a ``dask_jobqueue.SLURMCluster`` that submits ``slurm.jobs`` Slurm
  jobs of ``slurm.cores`` cores each (one single-threaded worker process per core by
  default); see :class:`SlurmOptions` and ``docs/batch.md``.

Every worker must see the inputs and the output folder at the same paths (shared
storage): a job names files, and the worker reads the videos where they lie and writes the
results where a serial run would.

:func:`run_jobs` submits the jobs (each one :func:`studio.pipeline.batch.jobs.execute`
task), reports ``progress(jobs done, jobs total)``, polls ``cancel`` (True sets a Dask
``Event`` the running jobs poll through the pipeline's own cancel callback, cancels the
queued ones and raises :class:`studio.errors.Cancelled` after writing the manifest), and
rewrites the manifest atomically as jobs finish, so a run killed half-way leaves a
manifest of what was done and the records that let the next run skip it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from studio.errors import Cancelled

from .jobs import BatchError, Job, execute
from .manifest import BATCH_MANIFEST_FORMAT, write_manifest

__all__ = [
    "BatchResult",
    "EngineOptions",
    "SlurmOptions",
    "default_workers",
    "local_cluster",
    "make_slurm_cluster",
    "open_client",
    "run_jobs",
]

Progress = Callable[[int, int], None]
Cancel = Callable[[], bool]


#: The environment Dask's nanny gives each worker process it starts. Dask's default sets
#: ``MALLOC_TRIM_THRESHOLD_=65536`` (glibc then gives freed memory back to the system, and
#: maps it again, for every frame-sized array): an export in a worker took 1.5 times the CPU
#: time it takes in a plain process (1.4 s against 0.9 s for a 30-frame clip, and the same
#: 1.4 s with the variable set in a plain process; 256 MiB gives 0.9 s again). The
#: one-thread caps stay: N single-threaded processes use N cores.
WORKER_ENVIRON = {
    "MALLOC_TRIM_THRESHOLD_": 1 << 28,
    "OMP_NUM_THREADS": 1,
    "MKL_NUM_THREADS": 1,
    "OPENBLAS_NUM_THREADS": 1,
}
#: Dask settings of the workers the engine starts: no statistical profiler (it samples the
#: running job's stack every 10 ms; a track job of 12 small frames took 0.108 s of CPU in a
#: worker with it, 0.099 s without, 0.083 s in a plain process).
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}
_ENVIRON_KEY = "distributed.nanny.pre-spawn-environ"


def default_workers() -> int:
    """The cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@dataclass
class SlurmOptions:
    """How ``--cluster slurm`` asks Slurm for workers (``dask_jobqueue.SLURMCluster``).

    Attributes
    ----------
    jobs : Slurm jobs to submit (each typically one node)
    cores : cores per Slurm job (``--cpus-per-task``)
    processes : Dask worker processes per Slurm job (default ``cores``: one
        single-threaded worker per core, which is what the studio's jobs want)
    memory : memory per Slurm job, e.g. "16GB"
    walltime : time limit of each Slurm job, "HH:MM:SS"
    queue : partition (``-p``)
    account : account to charge (``-A``)
    job_extra : extra ``#SBATCH`` options, e.g. ``("--constraint=avx2",)``
    prologue : shell lines run before the worker starts, e.g.
        ``("module load ffmpeg", "source ~/studio/.venv/bin/activate")``
    python : the Python the workers run (default: this one)
    local_directory : node-local scratch folder for Dask's spill files
    log_directory : where Slurm writes each job's output
    interface : network interface the workers talk over (e.g. "ib0")
    """

    jobs: int = 1
    cores: int = 8
    processes: int | None = None
    memory: str = "16GB"
    walltime: str = "04:00:00"
    queue: str | None = None
    account: str | None = None
    job_extra: tuple[str, ...] = ()
    prologue: tuple[str, ...] = ()
    python: str | None = None
    local_directory: str | None = None
    log_directory: str | None = None
    interface: str | None = None

    def cluster_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``dask_jobqueue.SLURMCluster``."""
        # the workers' nanny reads its pre-spawn environment from the node's Dask config;
        # this variable is merged into it (see WORKER_ENVIRON)
        environ = [
            f'export DASK_DISTRIBUTED__NANNY__PRE_SPAWN_ENVIRON="{WORKER_ENVIRON}"',
            "export DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False",
        ]
        kw: dict[str, Any] = {
            "cores": int(self.cores),
            "processes": int(self.processes or self.cores),
            "memory": self.memory,
            "walltime": self.walltime,
            "job_extra_directives": list(self.job_extra),
            "job_script_prologue": [*environ, *self.prologue],
        }
        for name in ("queue", "account", "python", "local_directory", "log_directory"):
            v = getattr(self, name)
            if v:
                kw[name] = v
        if self.interface:
            kw["interface"] = self.interface
        return kw


@dataclass
class EngineOptions:
    """Where a batch runs (see the module docstring): ``workers`` local processes (None:
    :func:`default_workers`; 0: serially in this process), or ``scheduler`` (an address),
    or ``cluster="slurm"`` with ``slurm`` options; ``connect_timeout`` (seconds) for
    reaching a scheduler."""

    workers: int | None = None
    scheduler: str | None = None
    cluster: str | None = None
    slurm: SlurmOptions = field(default_factory=SlurmOptions)
    connect_timeout: float = 10.0

    def __post_init__(self) -> None:
        if self.cluster not in (None, "local", "slurm"):
            raise BatchError(f"unknown cluster {self.cluster!r} (known: local, slurm)")
        if self.cluster == "slurm" and self.scheduler:
            raise BatchError("give either a scheduler address or --cluster slurm, not both")
        if self.workers is not None and int(self.workers) < 0:
            raise BatchError(f"workers must be 0 (serial) or more, not {self.workers}")

    @property
    def serial(self) -> bool:
        return self.scheduler is None and self.cluster != "slurm" and self.workers == 0

    def describe(self) -> dict[str, Any]:
        """What the manifest records about the engine."""
        if self.scheduler:
            return {"engine": "dask", "scheduler": self.scheduler}
        if self.cluster == "slurm":
            return {"engine": "dask-jobqueue slurm", "slurm": asdict(self.slurm)}
        if self.serial:
            return {"engine": "serial"}
        return {"engine": "dask local", "workers": self.workers or default_workers()}


def make_slurm_cluster(options: SlurmOptions, scale: bool = True):
    """A ``dask_jobqueue.SLURMCluster`` for ``options``, scaled to ``options.jobs`` jobs
    unless ``scale`` is False (its ``job_script()`` is the script Slurm gets)."""
    try:
        from dask_jobqueue import SLURMCluster
    except ImportError as e:  # pragma: no cover - a dependency
        raise BatchError(f"--cluster slurm needs dask-jobqueue ({e})") from None
    cluster = SLURMCluster(**options.cluster_kwargs())
    if scale:
        cluster.scale(jobs=int(options.jobs))
    return cluster


def local_cluster(n_workers: int):
    """The ``distributed.LocalCluster`` the engine starts for ``workers=N``: N worker
    processes of one thread each, started with :data:`WORKER_ENVIRON` and
    :data:`WORKER_CONFIG`, on a free dashboard port. Close it (or use it as a context
    manager) when done."""
    import dask
    from distributed import LocalCluster

    with dask.config.set({_ENVIRON_KEY: dict(WORKER_ENVIRON), **WORKER_CONFIG}):
        return LocalCluster(
            n_workers=int(n_workers),
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.ERROR,
        )


def _probe_scheduler(address: str, timeout_s: float) -> None:
    """Connect to the scheduler at ``address`` once and hang up; ``OSError`` (or
    ``TimeoutError``) when it does not answer within ``timeout_s``.

    Before a ``Client`` is made for it: a ``Client`` whose connection fails raises from its
    constructor with its event-loop thread ("IO loop") already started and no object left
    to close it, so every failed attempt left a thread running for the rest of the process
    (distributed 2026.11). The probe runs on a thread of its own (its own asyncio loop, also
    when the caller's thread runs one, as in Jupyter) that has ended when this returns."""
    import asyncio
    import threading

    from distributed.comm import connect
    from distributed.security import Security

    args = Security().get_connection_args("client")  # the TLS the config asks for, as Client

    async def probe() -> None:
        comm = await connect(address, timeout=f"{timeout_s}s", **args)
        await comm.close()

    failure: list[BaseException] = []

    def run() -> None:
        try:
            asyncio.run(probe())
        except BaseException as e:  # noqa: BLE001 - raised on the caller's thread
            failure.append(e)

    t = threading.Thread(target=run, name="studio: Dask scheduler probe", daemon=True)
    t.start()
    t.join(timeout_s + 30.0)  # connect() gives up after timeout_s
    if t.is_alive():
        raise TimeoutError(f"no answer within {timeout_s:g} s")
    if failure:
        raise failure[0]


@contextlib.contextmanager
def open_client(options: EngineOptions) -> Iterator[Any]:
    """A ``distributed.Client`` for ``options`` (not for serial runs); the cluster it
    started, if any, is closed on exit."""
    from distributed import Client

    if options.serial:
        raise BatchError("a serial run (workers=0) uses no Dask client")
    cluster = None
    try:
        if options.scheduler:
            try:
                _probe_scheduler(options.scheduler, options.connect_timeout)
                client = Client(options.scheduler, timeout=f"{options.connect_timeout}s")
            except (OSError, TimeoutError, ValueError) as e:  # (ValueError: a bad address)
                raise BatchError(
                    f"cannot reach the Dask scheduler at {options.scheduler} ({e})"
                ) from None
        else:
            if options.cluster == "slurm":
                cluster = make_slurm_cluster(options.slurm)
            else:
                cluster = local_cluster(int(options.workers or default_workers()))
            client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()


@dataclass
class BatchResult:
    """The outcome of :func:`run_jobs`: the manifest entries (one per job, in the jobs'
    order), counts and the wall time."""

    manifest_path: Path | None
    entries: list[dict]
    seconds: float
    engine: dict[str, Any]

    def count(self, status: str) -> int:
        return sum(1 for e in self.entries if e.get("status") == status)

    @property
    def n_ok(self) -> int:
        return self.count("ok")

    @property
    def n_skipped(self) -> int:
        return self.count("skipped")

    @property
    def n_failed(self) -> int:
        return self.count("failed")

    @property
    def failed(self) -> list[dict]:
        return [e for e in self.entries if e.get("status") not in ("ok", "skipped")]


class _Manifest:
    """The manifest of a running batch, rewritten (atomically) at most every
    ``interval`` seconds as jobs finish, and at the end."""

    def __init__(self, path, fmt, header, entries_key, entries, interval=0.5):
        self.path = None if path is None else Path(path)
        self.fmt, self.header, self.key = fmt, dict(header), entries_key
        self.entries = entries
        self.interval = interval
        self.t0 = time.perf_counter()
        self._last = 0.0

    def write(self, final: bool = False) -> None:
        if self.path is None:
            return
        now = time.perf_counter()
        if not final and now - self._last < self.interval:
            return
        self._last = now
        counts: dict[str, int] = {}
        for e in self.entries:
            counts[e["status"]] = counts.get(e["status"], 0) + 1
        head = {
            **self.header,
            "seconds": round(now - self.t0, 3),
            "finished": final,
            "counts": counts,
        }
        write_manifest(self.path, self.fmt, head, self.key, self.entries)


def run_jobs(
    jobs: Sequence[Job],
    engine: EngineOptions | None = None,
    manifest_path: str | Path | None = None,
    progress: Progress | None = None,
    cancel: Cancel | None = None,
    *,
    force: bool = False,
    quick: bool = False,
    header: Mapping[str, Any] | None = None,
    extra: Sequence[Mapping[str, Any]] | None = None,
    manifest_format: str = BATCH_MANIFEST_FORMAT,
    entries_key: str = "jobs",
    on_job: Callable[[dict], None] | None = None,
    client: Any = None,
) -> BatchResult:
    """Run ``jobs`` on ``engine`` and write their manifest.

    Parameters
    ----------
    jobs : the jobs; their outputs must differ
    engine : where to run (default: a local cluster of :func:`default_workers` processes)
    manifest_path : the manifest JSON, rewritten as jobs finish (None: none)
    progress : ``progress(jobs finished, jobs total)``, skipped jobs included
    cancel : polled a few times a second; True cancels the batch (see the module docstring)
    force : redo jobs whose outputs are current
    quick : trust files whose size and modification time are the stamped ones instead of
        hashing them again (see :func:`studio.pipeline.batch.jobs.execute`)
    header : extra top-level manifest fields
    extra : per job, fields put into its manifest entry before it runs (e.g. factors)
    manifest_format, entries_key : the manifest's ``format`` and the key of its entry list
    on_job : called with each job's entry as it finishes (in the caller's thread)
    client : an existing ``distributed.Client`` to use instead of ``engine``

    Returns
    -------
    BatchResult, entries in the jobs' order. Failed jobs are entries with ``status``
    "failed" and ``error``; they never stop the others.
    """
    engine = engine or EngineOptions()
    jobs = list(jobs)
    outs: dict[str, str] = {}
    for j in jobs:
        o = str(Path(j.output).resolve())
        if o in outs:
            raise BatchError(f"jobs {outs[o]!r} and {j.key!r} would both write {j.output}")
        outs[o] = j.key
    desc = engine.describe() if client is None else {"engine": "dask", "client": str(client)}
    entries: list[dict] = []
    for i, j in enumerate(jobs):
        e = {"key": j.key, "kind": j.kind}
        if extra is not None:
            e.update(extra[i])
        e.update(output=j.output, record=j.record, inputs=dict(j.inputs), status="pending")
        entries.append(e)
    import studio

    head = {
        "studio_version": studio.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **desc,
        **dict(header or {}),
    }
    man = _Manifest(manifest_path, manifest_format, head, entries_key, entries)
    man.write(final=False)
    total = len(jobs)
    state = {"done": 0}
    if progress is not None:
        progress(0, total)

    def finished(i: int, result: dict) -> None:
        entries[i].update(result)
        state["done"] += 1
        man.write()
        if on_job is not None:
            on_job(entries[i])
        if progress is not None:
            progress(state["done"], total)

    t0 = time.perf_counter()
    cancelled = False
    try:
        if client is not None:
            cancelled = _run_dask(client, jobs, force, quick, cancel, finished)
        elif engine.serial:
            for i, j in enumerate(jobs):
                if cancel is not None and cancel():
                    cancelled = True
                    break
                finished(i, execute(j, force, cancel=cancel, quick=quick))
                if entries[i]["status"] == "cancelled":
                    cancelled = True
                    break
        else:
            with open_client(engine) as c:
                cancelled = _run_dask(c, jobs, force, quick, cancel, finished)
    finally:
        for e in entries:
            if e["status"] == "pending":
                e["status"] = "cancelled" if cancelled else "not run"
        man.write(final=True)
    result = BatchResult(
        None if manifest_path is None else Path(manifest_path),
        entries,
        round(time.perf_counter() - t0, 3),
        desc,
    )
    if cancelled:
        raise Cancelled()
    return result


def _run_dask(
    client, jobs: list[Job], force: bool, quick: bool, cancel: Cancel | None, finished
) -> bool:
    """Submit every job, hand each result to ``finished(index, entry)``; True when the
    batch was cancelled."""
    from distributed import Event, wait

    token = uuid.uuid4().hex[:12]
    event_name = f"studio-batch-cancel-{token}"
    futures = {
        client.submit(
            execute,
            j.to_dict(),
            force,
            event_name,
            None,
            quick,
            key=f"studio-{j.kind}-{i}-{token}",
            pure=False,
            retries=0,
        ): i
        for i, j in enumerate(jobs)
    }
    pending = set(futures)
    while pending:
        try:
            done, pending = wait(pending, timeout=0.25, return_when="FIRST_COMPLETED")
        except TimeoutError:
            done = set()
        for f in done:
            finished(futures[f], _entry_of(f))
        if pending and cancel is not None and cancel():
            Event(event_name, client=client).set()
            client.cancel(list(pending))
            return True
    return False


def _entry_of(future) -> dict:
    """The job's entry from a finished future; a task that raised (a worker killed by the
    job, out of memory ...) becomes a failed entry."""
    if future.status == "finished":
        return future.result()
    if future.status == "cancelled":
        return {"status": "cancelled"}
    exc = future.exception()
    return {"status": "failed", "error": f"{type(exc).__name__}: {exc}"}
