"""Typed config models (the schema package), the YAML loader (loader.py) and the profiles (*.yaml)."""
