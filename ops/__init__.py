"""Operations around the flows: the ``ace`` command line, the session a command runs in
(servers, locks, signals) and the native scale-out stack. Imports flows; flows never import it."""

import os

# A Prefect API that answers "busy" (HTTP 503: its SQLite database locked or its connection pool
# taken, as under a sweep's load on 2 cores) is waited for about 4 minutes (backoff 2, 4, ... 128 s)
# before a call, and with it a cell, fails; Prefect's own 5 tries give up after about 1 minute.
# Set here, before Prefect is imported. The user's own value is kept.
PREFECT_CLIENT_DEFAULTS = {"PREFECT_CLIENT_MAX_RETRIES": "7"}
for _name, _value in PREFECT_CLIENT_DEFAULTS.items():
    os.environ.setdefault(_name, _value)

import flows  # noqa: E402, F401 - Prefect's defaults above first; flows guards ast.parse (flows/threadsafe_ast.py)
