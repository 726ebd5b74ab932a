"""Source converters: nuScenes, Waymo (WOMD Scenario / tf.Example, Perception Frame, v2 Parquet), ScenarioNet."""
