"""CS-LSTM's ``.mat`` layout (``TrainSet.mat`` / ``ValSet.mat`` / ``TestSet.mat``) and its reader
(its writer: ``pipeline.mat_writer``).

The layout of Deo & Trivedi's ``preprocess_data.m``, read by the public CS-LSTM, STDAN, WSiP, BAT and HLTP
loaders (``scipy.io.loadmat(path)["traj"]`` / ``["tracks"]``):

* ``traj`` (N, 47) single, one row per sample: 1 dsId, 2 vehicle id, 3 frame, 4 local X (lateral, ft, to the
  right of travel), 5 local Y (longitudinal, ft, along travel), 6 lane id (from the left), 7 lateral maneuver
  (1 keep, 2 left, 3 right), 8 longitudinal maneuver (1 normal, 2 braking), 9-47 the 13 x 3 social grid of
  vehicle ids (0 = empty), 13 cells per lane column (left, own, right), 90 ft behind first.
* ``tracks``: cell array (number of datasets x largest vehicle id), cell {dsId, vehId} the 3 x n single array
  [frame; X; Y] of that vehicle (every frame it has in that dataset), ``[]`` (a 0 x 0 double) where the split
  holds no such vehicle.

xtrack writes three more variables the loaders never read, so that ``ingest --format cslstm-mat`` gets back
exactly what was exported: ``xtrack`` (char: JSON with the format version, the source rate, the loader
arguments and every dataset's recording, carriageway and axes), ``xtrack_tracks`` (a cell array shaped like
``tracks``: 3 x n single [lane id; length m; width m] per vehicle and frame) and ``xtrack_vehicles`` (V x 4
double: dsId, vehicle id, source track id, index into ``schema.VEHICLE_CLASSES``).

Files are MATLAB level-5 MAT-files (MATLAB 5.0 to R2006a and later ``save -v7`` without compression; MATLAB,
Octave and ``scipy.io.loadmat`` read them), written by ``pipeline.mat_writer`` element by element in one
pass, little-endian, uncompressed, with no time stamp (same input, same bytes). Level 5 stores sizes as
32-bit counts, so one variable holds at most 4 GiB (22 million samples in one file's ``traj``); larger sets
need MATLAB's HDF5-based v7.3, which scipy cannot read.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xtrack.model.constants import GRID_CELLS
from xtrack.pipeline.errors import InputError

#: traj columns (0-based) and width
DS, VEH, FRAME, X, Y, LANE, LAT, LON = range(8)
GRID0 = 8
N_GRID = GRID_CELLS  # the social grid's 13 x 3 cells, one column each
N_COLS = GRID0 + N_GRID
#: the files, in split order
FILES: dict[str, str] = {"train": "TrainSet.mat", "val": "ValSet.mat", "test": "TestSet.mat"}
TRAJ, TRACKS = "traj", "tracks"
META, EXTRA_TRACKS, VEHICLES = "xtrack", "xtrack_tracks", "xtrack_vehicles"
FORMAT = "xtrack cslstm-mat 1"
#: rows of an xtrack_tracks cell
EXTRA_ROWS = 3


# ----------------------------------------------------------------------------------------------------
# reading (any writer: MATLAB's save -v7, scipy.io.savemat, pipeline.mat_writer)
@dataclass
class MatFile:
    """What a CS-LSTM ``.mat`` holds, checked (``read``): ``traj`` (N, 47) float64; ``tracks`` {(dsId, vehId):
    (n, 3) float64 frame, X, Y}; ``extra`` {(dsId, vehId): (n, 3) lane, length, width} and ``vehicles``
    (V, 4) where the file came from xtrack (else empty / None); ``meta`` the parsed ``xtrack`` JSON or {}."""

    traj: np.ndarray
    tracks: dict[tuple[int, int], np.ndarray]
    extra: dict[tuple[int, int], np.ndarray]
    vehicles: np.ndarray | None
    meta: dict


def _cells(path: Path, obj, name: str, rows: int) -> dict[tuple[int, int], np.ndarray]:
    """{(dsId, vehId) 1-based: (n, rows) array} of a loaded cell array (empty cells left out)."""
    if not isinstance(obj, np.ndarray) or obj.dtype != object or obj.ndim != 2:
        raise InputError(path, f"'{name}' is not a cell array (dsId x vehicle id)")
    out = {}
    for (i, j), a in np.ndenumerate(obj):
        a = np.asarray(a)
        if a.size == 0:
            continue
        if a.ndim != 2 or a.shape[0] != rows or a.dtype.kind not in "fiu":
            raise InputError(path, f"{name}{{{i + 1},{j + 1}}} is a {'x'.join(map(str, a.shape))} "
                                   f"{a.dtype} array, expected {rows} x n numbers")
        a = a.T.astype(np.float64)
        if not np.isfinite(a).all():
            raise InputError(path, f"{name}{{{i + 1},{j + 1}}} holds a non-finite value")
        out[(i + 1, j + 1)] = a
    return out


def read(path: str | Path) -> MatFile:
    """Load and check a ``.mat`` of the layout; InputError (one line) for anything else: not a MAT-file, v7.3,
    no ``traj`` / ``tracks``, a ``traj`` without 47 columns, non-finite values, ids or frames that are not
    whole numbers, a sample whose frame its vehicle's track does not hold."""
    import scipy.io

    path = Path(path)
    _check_expanded_size(path)
    try:
        d = scipy.io.loadmat(path)
    except NotImplementedError:
        raise InputError(path, "a MATLAB v7.3 (HDF5) file; save it as -v7 (scipy cannot read v7.3)") from None
    except (ValueError, TypeError, OSError, scipy.io.matlab.MatReadError) as e:
        raise InputError(path, f"not a MATLAB .mat file ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
    for v in (TRAJ, TRACKS):
        if v not in d:
            raise InputError(path, f"no '{v}' variable (a CS-LSTM .mat holds traj and tracks)")
    traj = np.asarray(d[TRAJ])
    if traj.dtype.kind not in "fiu" or traj.ndim != 2:
        raise InputError(path, "'traj' is not a numeric matrix")
    if traj.shape[1] != N_COLS and traj.size:
        raise InputError(path, f"'traj' has {traj.shape[1]} columns, expected {N_COLS} (dsId, vehId, frame, X, Y, "
                               "lane, lateral, longitudinal maneuver, 39 grid ids)")
    traj = traj.astype(np.float64).reshape(-1, N_COLS)
    if not np.isfinite(traj).all():
        r = int(np.flatnonzero(~np.isfinite(traj).all(1))[0])
        raise InputError(path, f"traj row {r + 1} holds a non-finite value")
    ints = traj[:, [DS, VEH, FRAME, LANE, LAT, LON, *range(GRID0, N_COLS)]]
    if (ints != np.round(ints)).any():
        raise InputError(path, "traj ids, frames, lanes, maneuvers and grid ids must be whole numbers")
    if (np.abs(ints) > ID_MAX).any():
        raise InputError(path, f"traj ids, frames, lanes and grid ids must be below 2^31 (found {np.abs(ints).max():.3g})")
    if traj.size and ((traj[:, [DS, VEH]] < 1).any() or (traj[:, GRID0:] < 0).any()):
        raise InputError(path, "traj dsId / vehicle ids must be >= 1 and grid ids >= 0")
    if not np.isin(traj[:, LAT], (1, 2, 3)).all():
        raise InputError(path, "traj lateral maneuvers (column 7) must be 1, 2 or 3")
    if not np.isin(traj[:, LON], (1, 2)).all():
        raise InputError(path, "traj longitudinal maneuvers (column 8) must be 1 or 2")
    tracks = _cells(path, d[TRACKS], TRACKS, 3)
    for k, a in tracks.items():
        f = a[:, 0]
        if (f != np.round(f)).any() or (f < 0).any() or (f > ID_MAX).any():
            raise InputError(path, f"tracks{{{k[0]},{k[1]}}}: frames must be whole numbers from 0 to 2^31 - 1")
    _check_samples(path, traj, tracks)
    meta = _checked_meta(path, d[META]) if META in d else {}
    extra = _cells(path, d[EXTRA_TRACKS], EXTRA_TRACKS, EXTRA_ROWS) if EXTRA_TRACKS in d else {}
    for k, a in extra.items():
        if k not in tracks or len(a) != len(tracks[k]):
            raise InputError(path, f"xtrack_tracks{{{k[0]},{k[1]}}} does not match tracks")
        lane = a[:, 0]
        if (lane != np.round(lane)).any() or (np.abs(lane) > ID_MAX).any():
            raise InputError(path, f"xtrack_tracks{{{k[0]},{k[1]}}}: lane ids must be whole numbers below 2^31")
    vehicles = _checked_vehicles(path, d[VEHICLES]) if VEHICLES in d else None
    return MatFile(traj, tracks, extra, vehicles, meta)


#: the largest id, frame or lane a file may hold: they become Int32 / Int64 columns and index arrays, and a
#: float64 cast to an integer past its range wraps silently
ID_MAX = 2**31 - 1


def _checked_meta(path: Path, raw) -> dict:
    """The ``xtrack`` variable's JSON, the fields the reader uses checked (a file is input: anyone can make
    one)."""
    try:
        meta = json.loads(str(np.asarray(raw).reshape(-1)[0]))
    except (ValueError, IndexError):
        raise InputError(path, "'xtrack' is not the JSON xtrack writes") from None
    rate = meta.get("rate_hz", 1.0) if isinstance(meta, dict) else None
    datasets = meta.get("datasets", []) if isinstance(meta, dict) else None
    ok = (isinstance(rate, (int, float)) and not isinstance(rate, bool) and isinstance(datasets, list)
          and all(isinstance(x, dict) and isinstance(x.get("ds_id"), int) and not isinstance(x["ds_id"], bool)
                  and 1 <= x["ds_id"] <= ID_MAX for x in datasets))
    if not ok:
        raise InputError(path, "'xtrack' is not the JSON xtrack writes (an object with a numeric rate_hz and "
                               "datasets with whole ds_id)")
    return meta


def _checked_vehicles(path: Path, raw) -> np.ndarray:
    """``xtrack_vehicles`` (V, 4) float64: dsId, vehicle id >= 1, source track id, class index, all whole."""
    from xtrack.pipeline.schema import VEHICLE_CLASSES

    a = np.asarray(raw)
    if a.dtype.kind not in "fiu" or a.ndim != 2 or (a.size and a.shape[1] != 4):
        raise InputError(path, "'xtrack_vehicles' is not a V x 4 numeric matrix (dsId, vehicle id, track id, class)")
    a = a.astype(np.float64).reshape(-1, 4)
    if not np.isfinite(a).all() or (a != np.round(a)).any() or (np.abs(a) > ID_MAX).any():
        raise InputError(path, "'xtrack_vehicles' must hold whole numbers below 2^31")
    if (a[:, :2] < 1).any() or (a[:, 3] < 0).any() or (a[:, 3] >= len(VEHICLE_CLASSES)).any():
        raise InputError(path, f"'xtrack_vehicles': dsId and vehicle ids must be >= 1 and classes 0 to "
                               f"{len(VEHICLE_CLASSES) - 1}")
    return a


_MI_COMPRESSED = 15
#: memory a loaded file takes per byte of its variables: scipy's arrays, their float64 copies and the frames
_LOAD_FACTOR = 3


def _check_expanded_size(path: Path) -> None:
    """Refuse (InputError, before anything is allocated) a level-5 file whose variables expand to more than
    the memory available for reading it: a compressed variable can expand a thousandfold (a 26 MB file
    standing for 25 GB), and scipy inflates each whole. The compressed variables are inflated here in
    bounded pieces, counted and thrown away, stopping as soon as the count passes the bound. Files of other
    versions (v4, v7.3) are left to scipy (v4 is never compressed; v7.3 is refused by ``read``)."""
    import zlib

    from xtrack.pipeline.io import guards

    cap = guards.memory_available() / _LOAD_FACTOR
    total = 0
    try:
        with open(path, "rb") as f:
            head = f.read(128)
            if len(head) < 128 or head[126:128] not in (b"IM", b"MI") or head[124:126] not in (b"\x00\x01", b"\x01\x00"):
                return
            order = "<" if head[126:128] == b"IM" else ">"
            while (tag := f.read(8)) and len(tag) == 8:
                kind, n = struct.unpack(order + "II", tag)
                if kind != _MI_COMPRESSED:
                    total += n
                    f.seek(n + (-n % 8), 1)
                else:
                    z, left = zlib.decompressobj(), n
                    while left > 0 and total <= cap:
                        buf = f.read(min(1 << 20, left))
                        if not buf:
                            break
                        left -= len(buf)
                        while buf and total <= cap:
                            total += len(z.decompress(buf, 1 << 24))
                            buf = z.unconsumed_tail
                        if z.eof:
                            break
                    f.seek(left, 1)
                if total > cap:
                    break
    except (OSError, zlib.error, struct.error):
        return  # damaged: scipy says how, below
    if total > cap:
        guards.check_memory(path, total * _LOAD_FACTOR, "reading this .mat file (its variables expand to at "
                                                        f"least {total / 2**30:.1f} GiB)")


def _check_samples(path: Path, traj: np.ndarray, tracks: dict[tuple[int, int], np.ndarray]) -> None:
    """InputError unless every traj row's (dsId, vehId, frame) is a frame of that vehicle's track."""
    if not traj.size:
        return
    keys = np.array(sorted(tracks), dtype=np.int64).reshape(-1, 2)
    frames = [tracks[tuple(k)][:, 0] for k in keys]
    if not frames:
        raise InputError(path, "tracks is empty but traj has samples")
    span = int(max(f.max() for f in frames)) + 2
    vmax = int(max(keys[:, 1].max(), traj[:, VEH].max())) + 1
    have = np.concatenate([(k[0] * vmax + k[1]) * span + f.astype(np.int64) for k, f in zip(keys, frames)])
    have.sort()
    want = (traj[:, DS].astype(np.int64) * vmax + traj[:, VEH].astype(np.int64)) * span + np.minimum(
        traj[:, FRAME].astype(np.int64), span - 1)
    i = np.clip(np.searchsorted(have, want), 0, have.size - 1)
    bad = np.flatnonzero(have[i] != want)
    if bad.size:
        r = int(bad[0])
        raise InputError(path, f"traj row {r + 1} (dsId {int(traj[r, DS])}, vehicle {int(traj[r, VEH])}, frame "
                               f"{int(traj[r, FRAME])}): its track in 'tracks' does not hold that frame "
                               f"({bad.size} such row(s))")
