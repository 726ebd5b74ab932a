# Reported results on MD-NEX Outdoor-Driving (nuScenes + Waymo subset), as published.
# These numbers were NOT measured by mdnex; they are shown only as labelled "reported" rows.
# sr and collision_rate are fractions (the papers print SR in percent); spl in [0, 1].
table: sota
benchmark: MD-NEX Outdoor-Driving (nuScenes + Waymo subset)
entries:
  - id: physnav-dg
    model: PhysNav-DG
    sr: 0.80
    spl: 0.55
    collision_rate: 0.026
    measured_by: XYZ-Drive paper, Table 2 ("PhysNav-DG (reported)")
    citation:
      title: "Vision-Language Fusion for Real-Time Autonomous Driving: Goal-Centered Cross-Attention of Camera, HD-Map, & Waypoints"
      authors: S. Patapati, T. Srinivasan, M. Ambati
      arxiv: "2507.23064"
      url: https://arxiv.org/abs/2507.23064
    original:
      title: "PhysNav-DG: A Novel Adaptive Framework for Robust VLM-Sensor Fusion in Navigation Applications"
      authors: T. Srinivasan, S. Patapati
      arxiv: "2505.01881"
      url: https://arxiv.org/abs/2505.01881
  - id: xyz-drive
    model: XYZ-Drive
    sr: 0.95
    spl: 0.80
    collision_rate: 0.010
    measured_by: XYZ-Drive paper, Table 2 ("XYZ-Drive (ours, Full)")
    citation:
      title: "Vision-Language Fusion for Real-Time Autonomous Driving: Goal-Centered Cross-Attention of Camera, HD-Map, & Waypoints"
      authors: S. Patapati, T. Srinivasan, M. Ambati
      arxiv: "2507.23064"
      url: https://arxiv.org/abs/2507.23064
  - id: novadrive
    model: NovaDrive
    sr: 0.84
    spl: 0.66
    collision_rate: 0.012
    measured_by: NovaDrive paper, nuScenes/Waymo subset of MD-NEX Outdoor
    citation:
      title: "Early Goal-Guided Multi-Scale Fusion for Real-Time Vision-Language Driving"
      authors: S. Patapati, T. Srinivasan
      arxiv: "2507.23042"
      url: https://arxiv.org/abs/2507.23042
