"""Rerun recordings of xtrack artifacts (windows, predictions, attention, tracks); never runs a model.

``viz.scene.load_scene`` reads and cross-checks the artifacts; ``viz.recording.write_recording`` writes one
.rrd through the loggers of ``viz.log`` (the per-target notes: ``viz.notes``), laid out by ``viz.blueprint``;
``viz.entities`` names every entity path; ``viz.geometry`` and ``viz.kinematics`` are the pure helpers.
Submodules import only downwards: entities, geometry <- scene <- kinematics <- log <- notes <- recording
(blueprint needs entities only).
"""
