"""``xtrack simulate``: SUMO highways recorded like highD drone recordings.

Modules, in the order the data flows:

* :mod:`.config`: :class:`SimConfig` (everything that determines a recording) and the vehicle-type table;
* :mod:`.tools`: finding and running the SUMO binaries;
* :mod:`.network`: the road (straight, or with on-/off-ramps and an auxiliary lane), demand and vTypes;
* :mod:`.run`: one recording: SUMO run -> FCD -> highD CSVs (or raw SUMO output) + ``NN_simulation.json``;
* :mod:`.convert`: FCD (read by :func:`xtrack.pipeline.ingest.sumo.read_fcd`) -> the three highD tables;
* :mod:`.corpus`: many recordings, one per seed, with parameters drawn from documented ranges.
"""

from xtrack.pipeline.sim.config import SimConfig
from xtrack.pipeline.sim.run import read_simulation, simulate

__all__ = ["SimConfig", "read_simulation", "simulate"]
