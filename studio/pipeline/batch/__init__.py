"""Batch work on all cores or a cluster, through Dask: many videos, many people, many stimuli.

* :mod:`.engine`: where jobs run (:class:`EngineOptions`: local worker processes, a running
  Dask scheduler, Slurm through dask-jobqueue) and :func:`run_jobs` (progress, cancel, the
  manifest);
* :mod:`.jobs`: a :class:`Job` (plain data), :func:`execute` (the task: skip when current,
  run, stamp the record), the per-worker model cache;
* :mod:`.manifest`: the manifest file (every job: status, time, worker, output hash);
* :mod:`.track_set`: ``studio track-set`` (one track CSV per video);
* :mod:`.label`: ``studio label`` (diverse frames auto-landmarked into a training folder).

Export sets (``studio export-set``) plan their jobs in :mod:`studio.pipeline.export.sets`
and run them here. The user guide is ``docs/batch.md``.
"""

from .engine import (
    BatchResult,
    EngineOptions,
    SlurmOptions,
    default_workers,
    local_cluster,
    make_slurm_cluster,
    open_client,
    run_jobs,
)
from .jobs import BatchError, Job, cached_model, execute, job_fingerprint, read_stamp
from .manifest import BATCH_MANIFEST_FORMAT, read_manifest

__all__ = [
    "BATCH_MANIFEST_FORMAT",
    "BatchError",
    "BatchResult",
    "EngineOptions",
    "Job",
    "SlurmOptions",
    "cached_model",
    "default_workers",
    "execute",
    "local_cluster",
    "job_fingerprint",
    "make_slurm_cluster",
    "open_client",
    "read_manifest",
    "read_stamp",
    "run_jobs",
]
