"""``ace stack`` and ``ace storage``: the commands that start the native services or check
the shared store of step state (docs/stack.md)."""

from __future__ import annotations

import argparse
import json
import sys
import time


def cmd_stack(args: argparse.Namespace) -> int:
    from ops import stack

    if args.action == "up":
        state = stack.up(args.workers, bind=args.bind, host=args.host)
        print(f"stack up in {state.get('startup_seconds', 0)} s; logs in {stack.stack_dir() / 'logs'}",
              file=sys.stderr)
        print("\n".join(f"export {k}={v}" for k, v in stack.client_env(state).items()))
    elif args.action == "down":
        stack.down()
        print("stack stopped", file=sys.stderr)
    elif args.action == "env":
        running = stack.read_state()
        if running is None:
            print("no stack is running (ace stack up)", file=sys.stderr)
            return 1
        print("\n".join(f"export {k}={v}" for k, v in stack.client_env(running).items()))
    else:
        print(json.dumps(stack.status(), indent=1))
    return 0


def cmd_storage(args: argparse.Namespace) -> int:
    """``ace storage check``: reach the store of step state with these credentials;
    ``init``: also make its bucket when missing, waiting up to ``--wait`` s for the store to
    answer (compose's ``bucket`` job runs it as the object store starts)."""
    from ops.session import SessionError
    from storage import StorageError, settings

    url = settings.storage_url()
    if url is None:
        print(f"step state is in the folders of ACE_HOME={settings.ace_home()} (ACE_STORAGE_URL is unset)")
        return 0
    backend = settings.backend("records")
    deadline = time.time() + (args.wait if args.action == "init" else 0)
    while True:
        try:
            if args.action == "init" and hasattr(backend, "create_bucket"):
                made = backend.create_bucket()
                print(f"{'made' if made else 'found'} the bucket of {url}")
            else:
                backend.check()
                print(f"{url}: reachable with these credentials")
            return 0
        except StorageError as err:
            if "unreachable" not in str(err) or time.time() >= deadline:
                raise SessionError(f"{err} (ACE_STORAGE_URL)") from err
            time.sleep(2)
