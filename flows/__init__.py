"""Prefect and MLflow glue. Importing this package sets Prefect/MLflow environment defaults
(never overriding the user's), before either library is imported."""

from flows import settings as _settings

_settings.configure_environment()
