"""Where step state lives: one place named by a URL, the same on every host that shares it.

``ACE_STORAGE_URL`` names it: unset (or a plain path) is a folder, ``$ACE_HOME`` by default,
laid out as before (artifacts, step records and ledgers beside the MLflow database);
``s3://bucket/prefix`` is an S3 bucket through fsspec/s3fs, with its endpoint and credentials
from the standard AWS variables or profile (``AWS_ENDPOINT_URL``, ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_PROFILE``), so that hosts pointed at one bucket share every
finished step.

The rooms:

- :mod:`storage.backends`: objects by key (bytes in, bytes out), with the two writes a store
  needs: an atomic overwrite, and a create that succeeds exactly once across every process and
  host (a hard link in a folder, a conditional ``If-None-Match`` put on S3: :mod:`storage.s3`);
- :mod:`storage.cache`: the local read-through copy of a remote store's objects, capped in size,
  least recently used evicted first, so each host downloads an object once;
- :mod:`storage.locks`: named exclusive locks, one host's (files) or every host's (PostgreSQL);
- :mod:`storage.slots`: a sweep's shares of the machine, which a lock's waiter lends out.

Nothing here knows what a step, a dataset or a model is (flows/artifacts.py and
flows/caching.py build the content-addressed store and the step records on top), and none of it
is part of a step's cache key: where a result is kept, and when it is computed, does not change
what it is.
"""

from storage.backends import Backend, LocalBackend, NotFound, StorageError, open_backend
from storage.s3 import S3Backend

__all__ = ["Backend", "LocalBackend", "NotFound", "S3Backend", "StorageError", "open_backend"]
