"""The algorithms of LSR and ACE as plain functions: typed inputs and outputs, explicit
seeds, no Prefect, no MLflow, no global state."""
