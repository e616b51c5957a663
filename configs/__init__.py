"""Typed config models (schema.py), the YAML loader (loader.py) and the profiles (*.yaml)."""
