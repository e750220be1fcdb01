# ingest: raw driving logs -> canonical scene shards (runs/<run>/ingest/scenes-*.parquet).
# These values equal the defaults of fte_pipeline.sources.stage.IngestConfig; `fte ingest --help` documents each.
sources:
  - type: av2
    root: data/sample/av2
  - type: scenarionet
    root: data/sample/nuscenes
stride_s: 0.5
map_radius: 100.0
agent_radius: 60.0
camera_windows: true
logs_per_shard: 1
parts_per_log: 1
navsim_scene_filter: ""
navsim_maps_root: ""
navsim_sensor_root: ""
max_scenes: 0
