"""Classical baselines: the expert ceiling, geometric trackers, a filter-based branch and the random floor.

``expert`` (privileged: replays the labels), ``pure-pursuit``, ``constant-velocity``,
``physnav-dg`` (PhysNav-DG re-implemented from the paper's description: adaptive Kalman fusion of
noisy sensors, a learned camera-cue branch, route tracking, templated explanation) and
``random`` (seeded).
"""
