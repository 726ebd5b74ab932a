"""The embedded procedural world: a town, its traffic and the raw nuScenes / Waymo files written from it.

Entry point: :func:`mdnex.synth.run.synthesize` (the ``mdnex synth`` command). Modules:
``world`` (town geometry), ``paths`` (lane-graph paths, ego route), ``traffic`` (10 Hz simulation),
``movers`` (its road users), ``explain`` (BDD-X-style explanations), ``camera`` (renderer),
``snapshot`` (state at any time), ``nuscenes_writer`` / ``nuscenes_map`` / ``can_bus`` (nuScenes dataroot),
``waymo_writer`` / ``waymo_map`` (Scenario and Frame TFRecords), ``scene`` (scene specs), ``fileio`` (atomic writes).
"""
