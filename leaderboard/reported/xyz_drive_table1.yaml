# XYZ-Drive paper, Table 1: ablations on MD-NEX Outdoor-Driving (nuScenes + Waymo subset).
# Reported values only (not measured by mdnex). sr is a fraction (the paper prints percent);
# delta_sr is in percentage points versus the full model, as printed.
table: ablations
benchmark: MD-NEX Outdoor-Driving (nuScenes + Waymo subset)
citation:
  title: "Vision-Language Fusion for Real-Time Autonomous Driving: Goal-Centered Cross-Attention of Camera, HD-Map, & Waypoints"
  authors: S. Patapati, T. Srinivasan, M. Ambati
  arxiv: "2507.23064"
  url: https://arxiv.org/abs/2507.23064
measured_by: XYZ-Drive paper, Table 1
entries:
  - {id: Full, model: XYZ-Drive, change: "full model",                    sr: 0.95, spl: 0.80, delta_sr: null}
  - {id: A1,   model: XYZ-Drive, change: "without goal tokens",           sr: 0.90, spl: 0.75, delta_sr: -5}
  - {id: A2,   model: XYZ-Drive, change: "without map tokens",            sr: 0.88, spl: 0.73, delta_sr: -7}
  - {id: A3,   model: XYZ-Drive, change: "vision only",                   sr: 0.84, spl: 0.70, delta_sr: -11}
  - {id: B1,   model: XYZ-Drive, change: "concatenation instead of cross-attention", sr: 0.92, spl: 0.77, delta_sr: -3}
  - {id: B2,   model: XYZ-Drive, change: "late fusion (after the LLM)",   sr: 0.91, spl: 0.76, delta_sr: -4}
  - {id: C1,   model: XYZ-Drive, change: "ViT-B/16 vision encoder",       sr: 0.93, spl: 0.78, delta_sr: -2}
  - {id: C2,   model: XYZ-Drive, change: "ResNet-50 vision encoder",      sr: 0.90, spl: 0.74, delta_sr: -5}
  - {id: D1,   model: XYZ-Drive, change: "VLM frozen",                    sr: 0.90, spl: 0.75, delta_sr: -5}
  - {id: D2,   model: XYZ-Drive, change: "mixer depth 1",                 sr: 0.91, spl: 0.76, delta_sr: -4}
  - {id: E1,   model: XYZ-Drive, change: "map at 0.4 m/px",               sr: 0.90, spl: 0.74, delta_sr: -5}
  - {id: E2,   model: XYZ-Drive, change: "map at 0.05 m/px",              sr: 0.95, spl: 0.79, delta_sr: 0}
  - {id: F1,   model: XYZ-Drive, change: "50% of the training data",      sr: 0.89, spl: 0.72, delta_sr: -6}
  - {id: F2,   model: XYZ-Drive, change: "25% of the training data",      sr: 0.83, spl: 0.67, delta_sr: -12}
  - {id: G1,   model: XYZ-Drive, change: "no temporal smoothness loss",   sr: 0.92, spl: 0.77, delta_sr: -3}
  - {id: G2,   model: XYZ-Drive, change: "no collision penalty",          sr: 0.93, spl: 0.77, delta_sr: -2}
