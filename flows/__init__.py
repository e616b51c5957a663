"""Prefect and MLflow glue. Importing this package sets Prefect/MLflow environment defaults
(never overriding the user's), before either library is imported, and puts ``ast.parse`` under a
lock (flows/threadsafe_ast.py) in every process that runs flows: a sweep's client, a worker's
flow run, a test."""

from flows import threadsafe_ast as _threadsafe_ast
from storage import settings as _settings

_settings.configure_environment()
_threadsafe_ast.install()  # the cells of a sweep, and Prefect's own work, are threads (see the module)
