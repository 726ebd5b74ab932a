"""Classical baselines: the expert ceiling, geometric trackers, a filter-based branch and the random floor.

``expert`` (privileged: replays the labels), ``pure-pursuit``, ``constant-velocity``,
``physnav-dg`` (adaptive Kalman filter + waypoint tracking + templated explanation) and
``random`` (seeded).
"""
