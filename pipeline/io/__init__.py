"""Paired Parquet writer/reader for every xtrack artifact, with atomic writes and JSON metadata, split by job:

============================  ============================================================================
``io.nodes``                  what a path is (file, directory, special file); input-file and name checks
``io.temps``                  temporaries and scratch folders named by their owner's pid; the stale ones of
                              dead processes (psutil) removed
``io.atomic``                 atomic writes (:func:`atomic_path`); inputs noted and re-checked before a rename
``io.parquet``                the Parquet writers (:func:`write_parquet`, :class:`ParquetStreamWriter`), the
                              ``xtrack`` metadata key
``io.spool``                  Arrow IPC spool files between pool workers and their parent
``io.readers``                an artifact's footer, metadata (checked), columns and table
``io.manifests``              the manifests of directory outputs and the rules for what each stage may list
``io.outputs``                output-path policy (:func:`check_output`) and removing what xtrack wrote
``io.guards``                 memory needed vs available; NaN / inf refused
``io.hashing``                content hashes of files and configs
``io.per_recording``          one recording's rows of an artifact, sorted by (track, frame)
============================  ============================================================================

Every write goes to a temporary file in the destination folder and is renamed into place only when it is
complete, so a failed stage never leaves a half-written artifact at ``--out``.

This package re-exports the public names of its submodules that the rest of xtrack uses (:data:`__all__`),
so every module keeps writing ``from xtrack.pipeline import io`` and ``io.<name>``; importers may move to the
submodules later. Names only the submodules share (``node_kind``, ``NAME_MAX``, ``read_head``,
``refusal_line``, ``remove_path``) are imported from their submodule; private helpers (``_rule``,
``_target_tag``, ...) live only in theirs.
"""

from xtrack.pipeline.errors import InputError  # (what every function here raises; tests catch io.InputError)
from xtrack.pipeline.io.atomic import atomic_path, check_inputs_unchanged, watch_inputs
from xtrack.pipeline.io.guards import check_memory, memory_available, refuse_non_finite
from xtrack.pipeline.io.hashing import hash_file, hash_json
from xtrack.pipeline.io.manifests import (
    MANIFEST,
    MANIFEST_RULES,
    manifest_entries,
    manifest_first,
    name_problem,
    own_file_problem,
    read_manifest,
    write_manifest,
)
from xtrack.pipeline.io.nodes import check_file, check_name_length
from xtrack.pipeline.io.outputs import check_output, remove_written, written_file_problem
from xtrack.pipeline.io.parquet import META_KEY, ParquetStreamWriter, dictionary_columns, write_parquet
from xtrack.pipeline.io.per_recording import (
    WORK_BYTES_PER_ROW,
    read_recording,
    recording_ids,
    recording_rows,
    sort_tracks,
)
from xtrack.pipeline.io.readers import (
    check_columns,
    num_rows,
    parquet_metadata,
    parquet_stage,
    read_meta,
    read_parquet,
    recordings,
)
from xtrack.pipeline.io.spool import spool_dir, spool_read, spool_write
from xtrack.pipeline.io.temps import SCRATCH_KINDS, pid_alive, remove_stale_temps, scratch_dir, temp_stem

__all__ = [
    "InputError",
    "atomic_path", "check_inputs_unchanged", "watch_inputs",
    "check_memory", "memory_available", "refuse_non_finite",
    "hash_file", "hash_json",
    "MANIFEST", "MANIFEST_RULES", "manifest_entries", "manifest_first", "name_problem", "own_file_problem",
    "read_manifest", "write_manifest",
    "check_file", "check_name_length",
    "check_output", "remove_written", "written_file_problem",
    "META_KEY", "ParquetStreamWriter", "dictionary_columns", "write_parquet",
    "WORK_BYTES_PER_ROW", "read_recording", "recording_ids", "recording_rows", "sort_tracks",
    "check_columns", "num_rows", "parquet_metadata", "parquet_stage", "read_meta", "read_parquet", "recordings",
    "spool_dir", "spool_read", "spool_write",
    "SCRATCH_KINDS", "pid_alive", "remove_stale_temps", "scratch_dir", "temp_stem",
]
