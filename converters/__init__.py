"""Source converters: nuScenes, Waymo (WOMD Scenario / tf.Example, Perception Frame, v2 Parquet), ScenarioNet.

Installed as ``mdnex.converters`` (the folder is mapped in pyproject.toml).
"""

# pyproject.toml maps this folder to mdnex.converters; importing it by its bare folder name (possible
# from the repository root) would load a second copy of every module.
if __name__ != "mdnex.converters":
    raise ImportError(f"import the converters/ folder as mdnex.converters, not as {__name__}")

