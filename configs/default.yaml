# The default profile: the paper's box-stacking setting at the project's default image size.
# Every value is the schema's default: configs/schema/ documents each key, says which ones
# were calibrated and where (docs/calibration.md), and is the only place defaults are written.
# Other profiles extend this one and list only what differs (smoke.yaml, faithful.yaml).
name: default
