import ast
import threading

import numpy as np

from flows import threadsafe_ast


def test_ast_parse_runs_one_thread_at_a_time_and_numpy_goes_through_it(tmp_path):
    threadsafe_ast.install()
    threadsafe_ast.install()  # idempotent: one wrapper
    assert ast.parse._ace_guarded and ast.parse.__wrapped__.__module__ == "ast"
    parsed = threading.Event()
    with threadsafe_ast._LOCK:  # while one thread parses, another waits
        t = threading.Thread(target=lambda: (ast.parse("x = 1"), parsed.set()))
        t.start()
        assert not parsed.wait(0.3)
    assert parsed.wait(10)
    t.join()
    assert ast.literal_eval("{'descr': '<f4', 'shape': (2,)}") == {"descr": "<f4", "shape": (2,)}  # re-entrant
    np.save(tmp_path / "a.npy", np.arange(3))
    seen = []
    real = threadsafe_ast._LOCK
    class Counting:
        def __enter__(self):
            seen.append(1)
            return real.__enter__()
        def __exit__(self, *exc):
            return real.__exit__(*exc)
    threadsafe_ast._LOCK = Counting()
    try:
        assert np.load(tmp_path / "a.npy").tolist() == [0, 1, 2]
    finally:
        threadsafe_ast._LOCK = real
    assert seen  # numpy's header parse took the lock
