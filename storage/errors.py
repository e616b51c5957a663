"""What a store raises (storage.backends, storage.s3)."""


class StorageError(RuntimeError):
    """The store cannot be reached or refuses this process (one line, naming the store)."""


class NotFound(FileNotFoundError):
    """No object under that key."""
