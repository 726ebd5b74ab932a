"""Waymo Open Dataset converters: WOMD Scenario and tf.Example, perception Frame and v2 Parquet.

Each reader decodes a log into a :class:`~mdnex.converters.waymo.log.WaymoLog`, which becomes a
``converters.assemble.SourceLog``; :func:`~mdnex.converters.waymo.convert.convert_waymo` drives
the resumable conversion. See ``docs/waymo.md``.
"""
